"""A model's own configuration in the repository: Triton's model configuration in its JSON form, as a model
folder's config.json or a load call's `parameters.config` (what tritonclient's `load_model(config=...)` sends).

Read from it: `version_policy`, `dynamic_batching.max_queue_delay_microseconds` (the batching window),
`dynamic_batching.default_queue_policy.max_queue_size` (the queue limit) and the work budgets
`parameters.max_work_gflop`, `parameters.max_work_s` (per request) and `parameters.max_queued_work_s` (the
queue). The fields this service's own `/v2/models/{name}/config` writes are accepted and
not read, so a fetched config can be sent back; anything else is refused, so a misspelt key is not ignored.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from service.repository.policy import VersionPolicy

# Keys our config endpoint writes that describe the model rather than configure it.
_DESCRIPTIVE = {"name", "platform", "backend", "max_batch_size", "input", "output"}
_READ = {"version_policy", "dynamic_batching", "parameters"}
# Work budgets a model may set for itself (the ServiceSettings fields of the same names).
_PARAMETERS_READ = {"max_work_gflop", "max_work_s", "max_queued_work_s"}
_PARAMETERS_DESCRIPTIVE = {"max_batch_rows", "sampler_settings"}


@dataclass(frozen=True)
class ModelConfig:
    # Versions to serve (None: the service's --version-policy).
    version_policy: VersionPolicy | None = None
    # Service settings this model overrides (ServiceSettings field names: queue_limit, max_delay_ms,
    # max_work_gflop, max_work_s, max_queued_work_s).
    overrides: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_json(cls, text: str | bytes, name: str, where: str) -> ModelConfig:
        """Parse; ValueError in one sentence naming `where` (the file or the load call) on anything wrong."""
        try:
            raw = json.loads(text)
        except (ValueError, RecursionError):
            raise ValueError(
                f"{where} is not valid JSON; write Triton's model configuration as JSON"
            ) from None
        try:
            return cls.from_dict(raw, name)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None

    @classmethod
    def from_file(cls, path: Path, name: str) -> ModelConfig:
        try:
            text = path.read_bytes()
        except OSError as exc:
            raise ValueError(f"{path} cannot be read ({exc.strerror})") from None
        return cls.from_json(text, name, str(path))

    @classmethod
    def from_dict(cls, raw: Any, name: str) -> ModelConfig:
        if not isinstance(raw, dict):
            raise ValueError("the model configuration must be a JSON object")
        unknown = sorted(set(raw) - _DESCRIPTIVE - _READ)
        if unknown:
            raise ValueError(
                f"unknown configuration keys {unknown}; this service reads {sorted(_READ)} (and accepts "
                f"{sorted(_DESCRIPTIVE)})"
            )
        if raw.get("name") not in (None, "", name):
            raise ValueError(f"the configuration names model {raw['name']!r}, not {name!r}")
        policy = (
            VersionPolicy.from_triton(raw["version_policy"])
            if raw.get("version_policy") is not None
            else None
        )
        overrides: dict[str, Any] = {}
        batching = raw.get("dynamic_batching") or {}
        if not isinstance(batching, dict) or set(batching) - {
            "max_queue_delay_microseconds",
            "default_queue_policy",
        }:
            raise ValueError(
                "dynamic_batching may hold max_queue_delay_microseconds and default_queue_policy.max_queue_size"
            )
        if "max_queue_delay_microseconds" in batching:
            overrides["max_delay_ms"] = (
                _number(batching["max_queue_delay_microseconds"], "max_queue_delay_microseconds") / 1000
            )
        queue = batching.get("default_queue_policy") or {}
        if not isinstance(queue, dict) or set(queue) - {"max_queue_size"}:
            raise ValueError("dynamic_batching.default_queue_policy may hold max_queue_size only")
        if "max_queue_size" in queue:
            size = _number(queue["max_queue_size"], "max_queue_size")
            if size < 1 or size % 1:
                raise ValueError(f"max_queue_size must be an integer >= 1, got {queue['max_queue_size']!r}")
            overrides["queue_limit"] = int(size)
        parameters = raw.get("parameters") or {}
        if not isinstance(parameters, dict):
            raise ValueError("parameters must be an object of {name: {string_value: ...}}")
        unknown = sorted(set(parameters) - _PARAMETERS_READ - _PARAMETERS_DESCRIPTIVE)
        if unknown:
            raise ValueError(f"unknown parameters {unknown}; this service reads {sorted(_PARAMETERS_READ)}")
        for key in sorted(_PARAMETERS_READ & set(parameters)):
            value = parameters[key]
            value = value.get("string_value") if isinstance(value, dict) else value
            number = _number(value, f"parameters.{key}")
            if number <= 0:
                raise ValueError(f"parameters.{key} must be > 0, got {value!r}")
            overrides[key] = number
        return cls(policy, overrides)


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{what} must be a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number, got {value!r}") from None
    if not number >= 0 or number == float("inf"):
        raise ValueError(f"{what} must be a finite number >= 0, got {value!r}")
    return number
