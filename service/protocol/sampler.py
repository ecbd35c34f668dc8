"""The tilted Langevin sampler's settings: `SamplerSpec`, the whole specification shared by the torch sampler
(training), the numpy/ONNX Runtime sampler (serving) and the model card's defaults; and `SamplerSettings`, the
part of it one request may change (plus a seed), derived from the spec's own fields.

Chains live in the normalised box: the action coordinates in [-1 - b, 1 + b] (b = boundary buffer, so a chain can
reach the action bounds without sticking to them), the return coordinate G in the data's [-1, 1] (a G above the
data's best return is no return the model has seen; with the buffer the tilt parked every chain at 1 + b). For each
state, N chains start uniform in the box, then K steps (IRvS paper, Algorithm 1, with the exponential tilt):

    g  = grad_y [ E(s, y) - eta_inv * G ]
    u  = clip(0.5 * g + sigma * eps, -c, c)        eps ~ N(0, I)
    y  = clip(y - alpha_k * u, box)                alpha_k: polynomial decay alpha_0 -> alpha_K, power p

The chain with the lowest tilted energy E - eta_inv * G is selected per state (``argmin``); or one chain is drawn
from softmax(-(E - eta_inv * G)) of the chains' final energies (``softmax``); or one is drawn from the tilted
density itself (``sample``): the chains' uniform starts are proposals, chain n is drawn with probability
softmax(-(E(y0_n) - eta_inv * G0_n)) (self-normalised importance sampling of exp(-(E - eta_inv * G))), and its end
point, the mode of the basin it started in, is returned. The chains' step noise is far below the temperature of
exp(-E), so they settle in modes rather than sample them: weighting the final energies favours the deepest mode,
while the start weights give each basin the mass the density puts in it (docs/results/didactic.md).
"""

from __future__ import annotations

import dataclasses
import re
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, WithJsonSchema, create_model
from pydantic.dataclasses import dataclass
from pydantic.fields import FieldInfo

SelectRule = Literal["argmin", "softmax", "sample"]
# Where the return coordinate's chains start and stay (normalised units).
RETURN_BOX = (-1.0, 1.0)


@dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class SamplerSpec:
    """Every setting of the sampler. A pydantic dataclass: validated on construction (ValueError with the
    reason), hashable (the batcher groups requests by it), and the model card's `sampler` field as it is."""

    steps: int = Field(100, ge=0, description="Langevin steps K.")
    step_size_init: float = Field(0.5, ge=0, description="Step size at the first step (alpha_0).")
    step_size_final: float = Field(1e-5, ge=0, description="Step size at the last step (alpha_K).")
    decay_power: float = Field(2.0, gt=0, description="Power of the polynomial decay between the two.")
    noise_scale: float = Field(
        0.5, ge=0, description="Scale sigma of the Gaussian noise added to half the gradient."
    )
    delta_clip: float = Field(0.5, gt=0, description="Clip c on each coordinate of the update direction u.")
    boundary_buffer: float = Field(
        0.05, ge=0, description="Boundary buffer b: chains live in [-1 - b, 1 + b]."
    )
    num_samples: int = Field(64, ge=1, description="Langevin chains per state (N).")
    eta_inv: float = Field(
        1.0,
        ge=0,
        allow_inf_nan=False,
        description="Exponential tilt eta^-1 on the predicted return (0: sample p(a, G | s) without preference).",
    )
    select: SelectRule = Field("argmin", description="How one chain per state is chosen.")

    def __post_init__(self) -> None:
        if self.step_size_final > self.step_size_init:
            raise ValueError(
                f"step_size_final ({self.step_size_final}) must not exceed step_size_init ({self.step_size_init})"
            )

    @property
    def box(self) -> tuple[float, float]:
        """The normalised box the action coordinates of the chains live in."""
        return -1.0 - self.boundary_buffer, 1.0 + self.boundary_buffer

    @property
    def return_box(self) -> tuple[float, float]:
        """The normalised box of the return coordinate G: the data's [-1, 1], no buffer."""
        return RETURN_BOX

    def step_sizes(self) -> np.ndarray:
        """alpha_k for k = 0..K-1: (alpha_0 - alpha_K) * (1 - k / (K - 1))^p + alpha_K, as float64."""
        if self.steps == 0:
            return np.zeros(0)
        if self.steps == 1:
            return np.array([self.step_size_init])
        frac = 1.0 - np.arange(self.steps, dtype=np.float64) / (self.steps - 1)
        return (self.step_size_init - self.step_size_final) * frac**self.decay_power + self.step_size_final

    def replace(self, **changes: Any) -> SamplerSpec:
        """A copy with some fields changed (None values are ignored)."""
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# The spec fields one request may change, and the caps past which a request is refused (422) instead of tying
# up the sampler. Every other spec field is the model's own (its card's defaults).
REQUEST_LIMITS: dict[str, FieldInfo] = {
    "eta_inv": Field(le=1e4),
    "num_samples": Field(le=4096),
    "steps": Field(le=1000),
    "select": Field(),
}


class _Settings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    def merged(self, **overrides: Any) -> Any:
        """These settings with the non-None overrides applied (validated)."""
        values = self.model_dump(exclude_none=True)
        values.update({k: v for k, v in overrides.items() if v is not None})
        return type(self).model_validate(values)

    def to_payload(self) -> dict[str, Any]:
        """The settings that are set, as they go into a request."""
        return self.model_dump(exclude_none=True, include=set(SETTINGS_FIELDS))

    def apply(self, spec: SamplerSpec) -> SamplerSpec:
        """`spec` with the spec fields these settings set (the seed is not part of a spec)."""
        return spec.replace(**{name: getattr(self, name) for name in REQUEST_LIMITS})


_SESSION_ID = re.compile(r"^[!-~]{1,256}$")


def _check_session_id(value: str) -> str:
    if not _SESSION_ID.fullmatch(value):
        raise ValueError(
            f"a session id is 1 to 256 printable ASCII characters without spaces, got {value[:40]!r}"
        )
    return value


# The JSON schema of an id (the validator says the same in one sentence).
SESSION_ID_SCHEMA: dict[str, Any] = {
    "type": "string",
    "minLength": 1,
    "maxLength": 256,
    "pattern": _SESSION_ID.pattern,
}
# A session id: one chunk of printable text (a key of the service's session store, never a path).
SessionId = Annotated[str, AfterValidator(_check_session_id), WithJsonSchema(SESSION_ID_SCHEMA)]


def _optional(name: str) -> tuple[Any, FieldInfo]:
    spec_field = SamplerSpec.__pydantic_fields__[name]
    return spec_field.annotation | None, FieldInfo.merge_field_infos(
        spec_field, REQUEST_LIMITS[name], default=None
    )


# Per-request sampler settings: the fields of REQUEST_LIMITS taken from SamplerSpec (None keeps the model card's
# default), plus the seed of the chains' start and noise (same seed, same observations and settings: same
# actions, also when merged with other requests), the request's deadline and its warm-start session. Subclassed by ActRequest; clients
# send it as it is.
SamplerSettings = create_model(
    "SamplerSettings",
    __base__=_Settings,
    __doc__="Per-request sampler settings; None keeps the model card's default.",
    **{name: _optional(name) for name in REQUEST_LIMITS},
    seed=(
        int | None,
        Field(None, ge=0, le=2**63 - 1, description="Seed of the chains: same seed, same actions."),
    ),
    deadline_ms=(
        float | None,
        Field(
            None,
            gt=0,
            le=3.6e6,
            allow_inf_nan=False,
            description="Milliseconds from arrival by which the answer is needed: refused at once (429) when the "
            "queue's estimated wait exceeds it, answered 504 if it passes while the request waits.",
        ),
    ),
    session=(
        SessionId | None,
        Field(
            None,
            description="Warm start: the service keeps the best of this request's final chains under this id "
            "and starts the id's next request (with as many rows) from them plus fresh uniform chains, so it "
            "needs fewer steps. One id per robot or episode; ids are forgotten after a time and when memory is "
            "short, and an unknown id starts cold.",
        ),
    ),
)
SETTINGS_FIELDS: tuple[str, ...] = tuple(SamplerSettings.model_fields)
