"""The model card: the JSON carried in an exported ONNX file's `metadata_props` under key `irvs`.

Defined once here (versioned) and imported by the trainer's exporter, so what is written is what is read.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from service.protocol.normalization import Normalization
from service.protocol.sampler import SamplerSpec

CARD_KEY = "irvs"
# 2: the training observations' range (`obs_low`, `obs_high`) and both tails of the energy quantiles. Cards of
# version 1 still load: without a range, the out-of-distribution flag measures from the mean.
SCHEMA_VERSION = 2
READ_VERSIONS = (1, 2)

AlgorithmName = Literal["irvs", "ibc", "bc", "rvs", "rvs-target"]
ENERGY_ALGORITHMS = ("irvs", "ibc")
RETURN_ALGORITHMS = ("irvs", "rvs", "rvs-target")


class ReturnInfo(BaseModel):
    """How G is defined and its raw range (the normalised [-1, 1] maps onto [low, high])."""

    model_config = ConfigDict(extra="forbid")

    definition: Literal["average", "cumulative"]
    # H_max of the average definition.
    horizon: int = Field(ge=1)
    low: float
    high: float
    # How the raw returns were mapped onto [-1, 1] in training: "minmax" (low, high = the data's min and max) or
    # "percentile" (low, high = two percentiles of the data's returns; returns beyond them were clipped).
    scaling: Literal["minmax", "percentile"] = "minmax"


class TrainingInfo(BaseModel):
    model_config = ConfigDict(extra="forbid")

    steps: int = Field(ge=0)
    seed: int
    # The resolved training config, as saved in the run folder.
    config: dict[str, Any] = Field(default_factory=dict)


class PrecisionCheck(BaseModel):
    """The export-time check of a reduced precision against fp32 on the dataset's states (`trainer export
    --precision`): served through the service's own engine, same chains and noise for both."""

    model_config = ConfigDict(extra="forbid")

    precision: Literal["bf16", "int8"]
    passed: bool
    # Dataset states the check ran on, chains per state and Langevin steps.
    states: int = Field(ge=1)
    chains: int = Field(ge=1)
    steps: int = Field(ge=0)
    # Fraction of (state, chain pair) orderings by energy that agree with fp32 on the same chains.
    ranking_agreement: float
    # Median and 90th percentile over states of the chosen action's distance to fp32's, in the normalised
    # [-1, 1] units, as a fraction of the box width 2 (max norm over action dims).
    action_error_median: float
    action_error_p90: float
    # The same measure between two fp32 runs with other initial chains and noise (the sampler's own spread).
    fp32_spread_p90: float
    # The bars it was held to (the action bar is the fp32 spread unless set by hand).
    min_ranking_agreement: float
    max_action_error_p90: float
    # Where it ran: runtime and version, CPU features (amx, avx512_bf16, none).
    runtime: str
    cpu: str
    checked_at: str = Field(default_factory=lambda: datetime.now(UTC).isoformat(timespec="seconds"))


# Levels `--ood-quantile` may name: an energy above the quantile at the level, or below the one at 1 - level, is
# out of distribution.
OOD_LEVELS = (0.9, 0.95, 0.975, 0.99, 0.995, 0.999)
# Quantile levels of the training energies a card records: both tails of every OOD level, and the quartiles.
ENERGY_QUANTILE_LEVELS = tuple(
    sorted({round(1 - level, 6) for level in OOD_LEVELS} | set(OOD_LEVELS) | {0.25, 0.5, 0.75})
)


class EnergyQuantiles(BaseModel):
    """Quantiles of the chosen action's energy on the training data's states, from the exported graph through the
    service's own sampler at the card's sampler defaults (`trainer export`): an answer whose energy lies beyond
    one of them is flagged out of distribution (`irvs-service --ood-quantile`). Energies depend on the sampler
    settings (fewer steps or chains leave higher energies), so the flag compares like with like at the defaults."""

    model_config = ConfigDict(extra="forbid")

    # Dataset states sampled, the seed of their draw and of the sampler.
    states: int = Field(ge=1)
    seed: int = 0
    # Level (as text, e.g. "0.99") -> energy at that quantile.
    quantiles: dict[str, float]

    def threshold(self, level: float) -> float:
        """The energy at `level`; ValueError naming the recorded levels when it is not one of them."""
        for key, value in self.quantiles.items():
            if abs(float(key) - level) < 1e-9:
                return value
        raise ValueError(
            f"the model card records energy quantiles at {', '.join(self.quantiles)}, not at {level:g}; pick one "
            "of those"
        )

    def flags(self, energies: Any, level: float) -> np.ndarray:
        """Per row: the energy lies in either tail, above the quantile at `level` or below the one at 1 - level
        (a ReLU energy net can fall without bound away from its data, as well as rise). A card of schema 1
        records the upper levels only: then the upper tail alone."""
        energies = np.asarray(energies, dtype=np.float64)
        out = energies > self.threshold(level)
        lower = [v for k, v in self.quantiles.items() if abs(float(k) - (1 - level)) < 1e-9]
        if lower:
            out |= energies < lower[0]
        return out


class ModelCard(BaseModel):
    """Everything the service needs to serve the graph, and what a user needs to know where it came from."""

    model_config = ConfigDict(extra="forbid")

    schema_version: int = SCHEMA_VERSION
    algorithm: AlgorithmName
    obs_dim: int = Field(ge=1)
    act_dim: int = Field(ge=1)
    # Key order used to flatten dict observations into the obs vector (None: flat observation space).
    obs_keys: list[str] | None = None
    # Raw action bounds: the normalised [-1, 1] maps onto [low, high] per dimension.
    action_low: list[float]
    action_high: list[float]
    # Observation standardisation (already inside the graph; recorded for clients and audits).
    obs_mean: list[float]
    obs_std: list[float]
    # Per coordinate, the smallest and largest raw observation of the training episodes (the out-of-distribution
    # flag's observation check); None on cards of schema 1.
    obs_low: list[float] | None = None
    obs_high: list[float] | None = None
    returns: ReturnInfo | None = None
    sampler: SamplerSpec | None = None
    # Energy-model graph size (for FLOP accounting); None for explicit models.
    width: int | None = None
    depth: int | None = None
    dataset_id: str
    env_id: str | None = None
    env_kwargs: dict[str, Any] = Field(default_factory=dict)
    ref_min_score: float | None = None
    ref_max_score: float | None = None
    training: TrainingInfo
    # Reduced precisions checked at export (`trainer export --precision`), by name; fp32 is the reference.
    precisions: dict[str, PrecisionCheck] = Field(default_factory=dict)
    # Energies of the chosen action on training states, for the out-of-distribution flag (energy models; None
    # when the export could not read the dataset).
    energy_quantiles: EnergyQuantiles | None = None
    # How the model was chosen and what it scored, where that was measured (e.g. `trainer reproduce robotic`:
    # dataset, budget, selected eta_inv, selection and test scores); None when the file records no evaluation.
    evaluation: dict[str, Any] | None = None
    created_at: str = Field(default_factory=lambda: datetime.now(UTC).isoformat(timespec="seconds"))

    @field_validator("schema_version")
    @classmethod
    def _known_version(cls, value: int) -> int:
        if value not in READ_VERSIONS:
            raise ValueError(
                f"model card schema version {value} is not supported (this service reads versions {_versions()}); "
                "re-export the model with a matching trainer"
            )
        return value

    @model_validator(mode="after")
    def _consistent(self) -> ModelCard:
        if len(self.action_low) != self.act_dim or len(self.action_high) != self.act_dim:
            raise ValueError(
                f"action bounds have {len(self.action_low)}/{len(self.action_high)} entries for act_dim {self.act_dim}"
            )
        if len(self.obs_mean) != self.obs_dim or len(self.obs_std) != self.obs_dim:
            raise ValueError(
                f"observation statistics have {len(self.obs_mean)}/{len(self.obs_std)} entries for obs_dim {self.obs_dim}"
            )
        if (self.obs_low is None) != (self.obs_high is None):
            raise ValueError("the observation range needs both obs_low and obs_high, or neither")
        if self.obs_low is not None and self.obs_high is not None:
            if len(self.obs_low) != self.obs_dim or len(self.obs_high) != self.obs_dim:
                raise ValueError(
                    f"the observation range has {len(self.obs_low)}/{len(self.obs_high)} entries for obs_dim "
                    f"{self.obs_dim}"
                )
            if any(lo > hi for lo, hi in zip(self.obs_low, self.obs_high, strict=True)):
                raise ValueError("the observation range has a coordinate whose obs_low exceeds its obs_high")
        if self.is_energy_model and self.sampler is None:
            raise ValueError(f"an energy model ({self.algorithm}) needs sampler defaults in its card")
        if self.uses_return and self.returns is None:
            raise ValueError(
                f"a return-aware model ({self.algorithm}) needs the return definition in its card"
            )
        return self

    @property
    def is_energy_model(self) -> bool:
        return self.algorithm in ENERGY_ALGORITHMS

    @property
    def uses_return(self) -> bool:
        return self.algorithm in RETURN_ALGORITHMS

    def validated_precisions(self) -> dict[str, bool]:
        """Precision -> whether it passed its export check (fp32 always counts as validated)."""
        return {"fp32": True, **{name: check.passed for name, check in self.precisions.items()}}

    @property
    def normalization(self) -> Normalization:
        ret_low, ret_high = (self.returns.low, self.returns.high) if self.returns else (0.0, 0.0)
        return Normalization(
            obs_mean=tuple(self.obs_mean),
            obs_std=tuple(self.obs_std),
            action_low=tuple(self.action_low),
            action_high=tuple(self.action_high),
            return_low=ret_low,
            return_high=ret_high,
        )

    def to_json(self) -> str:
        return self.model_dump_json()

    @classmethod
    def from_json(cls, text: str) -> ModelCard:
        raw = json.loads(text)
        if isinstance(raw, dict) and raw.get("schema_version", SCHEMA_VERSION) not in READ_VERSIONS:
            # Say the version problem alone, not every field a future schema may have changed.
            raise ValueError(
                f"model card schema version {raw.get('schema_version')} is not supported (this service reads "
                f"versions {_versions()}); re-export the model with a matching trainer"
            )
        return cls.model_validate(raw)


def _versions() -> str:
    return " and ".join(str(v) for v in READ_VERSIONS)
