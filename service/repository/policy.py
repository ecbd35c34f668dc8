"""Which versions of a model are served: Triton's `version_policy` (latest N, all, or listed versions), per
service (`--version-policy`) and per model (its config.json or a load call's config)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

PolicyKind = Literal["latest", "all", "specific"]
POLICY_SYNTAX = "latest, latest:N, all, or specific:V1,V2,..."


@dataclass(frozen=True)
class VersionPolicy:
    kind: PolicyKind = "latest"
    # latest: how many of the newest versions.
    num_versions: int = 1
    # specific: the versions served (each one that exists).
    versions: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in ("latest", "all", "specific"):
            raise ValueError(f"a version policy is {POLICY_SYNTAX}; got kind {self.kind!r}")
        if self.kind == "latest" and self.num_versions < 1:
            raise ValueError(f"a latest version policy serves at least 1 version, got {self.num_versions}")
        if self.kind == "specific" and (not self.versions or min(self.versions) < 1):
            raise ValueError(f"a specific version policy lists versions >= 1, got {list(self.versions)}")

    def select(self, available: Iterable[int]) -> list[int]:
        """The versions of `available` this policy serves, newest first."""
        newest = sorted(set(available), reverse=True)
        if self.kind == "latest":
            return newest[: self.num_versions]
        if self.kind == "specific":
            return [v for v in newest if v in self.versions]
        return newest

    @classmethod
    def parse(cls, text: str) -> VersionPolicy:
        """From the flag's syntax: `latest` (1), `latest:2`, `all`, `specific:1,3`."""
        kind, _, rest = text.strip().partition(":")
        try:
            if kind == "latest":
                return cls("latest", int(rest) if rest else 1)
            if kind == "all" and not rest:
                return cls("all")
            if kind == "specific":
                return cls("specific", versions=tuple(int(v) for v in rest.split(",") if v.strip()))
        except ValueError as exc:
            if "invalid literal" not in str(exc):
                raise
        raise ValueError(f"a version policy is {POLICY_SYNTAX}; got {text!r}")

    @classmethod
    def from_triton(cls, value: Any) -> VersionPolicy:
        """From Triton's JSON form: {"latest": {"num_versions": 2}}, {"all": {}}, {"specific": {"versions":
        [1, 3]}} (numbers may be strings, as protobuf's JSON writes int64)."""
        if not isinstance(value, dict) or len(value) != 1:
            raise ValueError(
                'version_policy must be one of {"latest": {"num_versions": N}}, {"all": {}} or {"specific": '
                f'{{"versions": [...]}}}}, got {value!r}'
            )
        kind, body = next(iter(value.items()))
        body = {} if body is None else body
        if not isinstance(body, dict):
            raise ValueError(f"version_policy.{kind} must be an object, got {body!r}")
        try:
            if kind == "latest" and set(body) <= {"num_versions"}:
                return cls("latest", _integer(body.get("num_versions", 1)))
            if kind == "all" and not body:
                return cls("all")
            if kind == "specific" and set(body) == {"versions"} and isinstance(body["versions"], list):
                return cls("specific", versions=tuple(_integer(v) for v in body["versions"]))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"version_policy.{kind}: {exc}") from None
        raise ValueError(
            f"version_policy {value!r} is not latest (num_versions), all, or specific (versions)"
        )

    def to_triton(self) -> dict[str, Any]:
        if self.kind == "latest":
            return {"latest": {"num_versions": self.num_versions}}
        if self.kind == "specific":
            return {"specific": {"versions": list(self.versions)}}
        return {"all": {}}

    def __str__(self) -> str:
        if self.kind == "latest":
            return f"latest:{self.num_versions}"
        if self.kind == "specific":
            return "specific:" + ",".join(str(v) for v in self.versions)
        return "all"


def _integer(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | str):
        raise TypeError(f"expected an integer, got {value!r}")
    if isinstance(value, str) and not (value.isascii() and value.isdigit()):
        raise ValueError(f"expected an integer, got {value!r}")
    return int(value)
