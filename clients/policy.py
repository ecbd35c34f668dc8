"""The one interface every way of getting actions shares: `infer(observations) -> ActResult` plus `reset()`.

HttpPolicy, AsyncHttpPolicy (awaitable `infer`), ZenohPolicy and LocalPolicy implement it, so the sim adapter and
the controller adapter work with any of them. Results are numpy arrays in raw units.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, get_args, get_origin, runtime_checkable

import numpy as np
from pydantic import ValidationError

from service.protocol.errors import validation_message
from service.protocol.keys import check_name
from service.protocol.sampler import REQUEST_LIMITS, SamplerSettings, SamplerSpec
from service.protocol.schemas import ActRequest, ActResponse

__all__ = [
    "ActResult",
    "Policy",
    "SamplerSettings",
    "as_observation_batch",
    "build_request",
    "parse_response",
    "parse_target",
]


@dataclass
class ActResult:
    # Actions [B, act_dim] in raw units.
    actions: np.ndarray
    # Predicted returns [B] in raw units (None for models without a return).
    returns: np.ndarray | None
    # Energy of the selected chain [B] (None for explicit models).
    energies: np.ndarray | None
    # Name the service serves the model under.
    model: str
    # Server-side timing: queue_ms, sampler_ms, batch_rows (rows in the sampler call that served it).
    timing: dict[str, float] = field(default_factory=dict)
    # Client-side round trip in milliseconds (the whole call, retries included).
    latency_ms: float = 0.0
    # The request id the service echoed (Zenoh stream mode sets one).
    id: str | None = None
    # [B] out-of-distribution flags (service.protocol.ood: the service's --ood-sigma and --ood-quantile); None
    # without the flag.
    ood: np.ndarray | None = None
    # The model version that served the request (None from a service without a model repository).
    version: int | None = None


@runtime_checkable
class Policy(Protocol):
    def infer(self, observations: Any, **settings: Any) -> ActResult:
        """Observations [B, obs_dim] (or one [obs_dim]) -> actions for each row."""
        ...

    def reset(self) -> None:
        """Forget any per-episode state (called at every episode start)."""
        ...


def as_observation_batch(observations: Any) -> np.ndarray:
    """[B, obs_dim] float32 from a batch or one observation, refusing empty, ragged or non-finite input early."""
    try:
        arr = np.asarray(observations, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"observations must be numbers of one shape [B, obs_dim]: {exc}") from None
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"observations must have shape [B, obs_dim] with B, obs_dim >= 1, got {arr.shape}")
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(f"observations must be finite; row {bad[0]} column {bad[1]} is {arr[tuple(bad)]}")
    return arr


def build_request(
    observations: Any,
    settings: SamplerSettings,
    request_id: str | None = None,
    *,
    model: str | None = None,
    version: int | None = None,
) -> dict[str, Any]:
    """The POST /act (and Zenoh) JSON payload, checked against the service's own schema; `model` and `version`
    name what to ask (none: the service's one model, its newest ready version)."""
    batch = as_observation_batch(observations)
    try:
        request = ActRequest(
            observations=batch.tolist(), id=request_id, model=model, version=version, **settings.to_payload()
        )
    except ValidationError as exc:
        raise ValueError(f"the request would be refused: {validation_message(list(exc.errors()))}") from None
    return request.model_dump(exclude_none=True)


def parse_response(raw: Any, latency_ms: float = 0.0) -> ActResult:
    """An /act answer (HTTP body or Zenoh payload, already decoded JSON) -> ActResult."""
    answer = ActResponse.model_validate(raw)
    actions = np.asarray(answer.actions, dtype=np.float32)
    if actions.ndim != 2:
        raise ValueError(f"the answer's actions have shape {actions.shape}, expected [B, act_dim]")
    return ActResult(
        actions=actions,
        returns=None if answer.returns is None else np.asarray(answer.returns, dtype=np.float32),
        energies=None if answer.energies is None else np.asarray(answer.energies, dtype=np.float32),
        model=answer.model,
        timing=answer.timing.model_dump(),
        latency_ms=latency_ms,
        id=answer.id,
        ood=None if answer.ood is None else np.asarray(answer.ood, dtype=bool),
        version=answer.version,
    )


def parse_target(text: str) -> tuple[str, int | None]:
    """`NAME` or `NAME:VERSION` (a model and one of its versions) -> (name, version or None)."""
    name, sep, version = text.partition(":")
    check_name(name, hint="give NAME or NAME:VERSION with a name that does; ")
    if not sep:
        return name, None
    if not (version.isascii() and version.isdigit()) or int(version) < 1:
        raise ValueError(f"the version in {text!r} must be an integer >= 1 (NAME:VERSION)")
    return name, int(version)


def error_message(raw: Any) -> str:
    """The human message from an error body: FastAPI's {"detail": ...}, {"error": ...} or {"message": ...}."""
    if isinstance(raw, dict):
        for key in ("message", "error", "detail"):
            if key in raw:
                value = raw[key]
                if isinstance(value, list):  # FastAPI validation errors: a list of {loc, msg}
                    return "; ".join(str(v.get("msg", v)) if isinstance(v, dict) else str(v) for v in value)
                if isinstance(value, dict):
                    return error_message(value)
                return str(value)
    return str(raw)[:500]


def add_sampler_arguments(parser: argparse.ArgumentParser, defaults_from: str) -> None:
    """The per-request sampler settings as command-line flags (--eta-inv, --num-samples, ...), made from the
    settings schema itself: its fields, types and descriptions. `defaults_from` says whose defaults apply."""
    for name in REQUEST_LIMITS:
        annotation = SamplerSpec.__pydantic_fields__[name].annotation
        kind: dict[str, Any] = (
            {"choices": get_args(annotation)} if get_origin(annotation) is Literal else {"type": annotation}
        )
        description = (SamplerSettings.model_fields[name].description or "").rstrip(".")
        parser.add_argument(
            "--" + name.replace("_", "-"), dest=name, help=f"{description} (default: {defaults_from})", **kind
        )


def sampler_arguments(args: argparse.Namespace) -> SamplerSettings:
    """The settings given by `add_sampler_arguments`' flags (None where not given), checked by the schema."""
    try:
        return SamplerSettings(**{name: getattr(args, name) for name in REQUEST_LIMITS})
    except ValidationError as exc:
        raise ValueError(validation_message(list(exc.errors()))) from None
