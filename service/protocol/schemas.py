"""Request, answer and error schemas of the service, shared by HTTP (`POST /act`, KServe v2) and Zenoh.

Plain pydantic: clients build and read payloads with these very classes, so a request the service would refuse
fails in the client with the same rule.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

from pydantic import BaseModel, ConfigDict, Field, Strict, field_validator

from service.protocol.keys import NAME_PATTERN
from service.protocol.sampler import SamplerSettings


class ActRequest(SamplerSettings):
    """`POST /act` and the Zenoh payload: a batch of raw observations, flattened in the card's key order."""

    # [B, obs_dim] raw observations (at least one row of at least one number; the validator below says so).
    # Numbers only (strict: true/false are not 1.0/0.0).
    observations: list[list[Annotated[float, Strict()]]] = Field(
        json_schema_extra={
            "minItems": 1,
            "items": {"type": "array", "items": {"type": "number"}, "minItems": 1},
        }
    )
    # Echoed in the answer so a pub-sub client can match answers to requests.
    id: str | None = Field(default=None, max_length=256)
    # The model to ask (a service serving one model takes requests without it; over Zenoh the key names it) and
    # its version (default: the newest ready one).
    model: str | None = Field(default=None, pattern=f"^{NAME_PATTERN.pattern}$", max_length=256)
    version: int | None = Field(default=None, ge=1, le=2**63 - 1)

    @field_validator("observations")
    @classmethod
    def _rectangular_finite(cls, rows: list[list[float]]) -> list[list[float]]:
        if not rows:
            raise ValueError("observations is empty; send at least one row [[...obs_dim floats...]]")
        width = len(rows[0])
        for i, row in enumerate(rows):
            if len(row) != width:
                raise ValueError(
                    f"observations rows differ in length (row 0 has {width}, row {i} has {len(row)})"
                )
            if not all(map(math.isfinite, row)):
                raise ValueError(f"observations row {i} holds NaN or Inf; send finite numbers only")
        return rows


class Timing(BaseModel):
    # Time from arrival to the start of the sampler call that served it.
    queue_ms: float
    # Duration of that sampler call (shared by every request merged into it).
    sampler_ms: float
    # Observation rows in that sampler call (this request's and any merged with it).
    batch_rows: int = 1
    # Langevin steps that call ran: fewer than asked when a deadline stopped the chains early (None: explicit).
    steps: int | None = None
    # Rows that started from their session's kept chains (0: cold); None when the request named no session.
    warm_rows: int | None = None


class ActResponse(BaseModel):
    # [B, act_dim] raw-unit actions, within the card's action bounds.
    actions: list[list[float]]
    # [B] raw-unit predicted returns (return-aware models), else None.
    returns: list[float] | None = None
    # [B] energies of the selected chains (energy models), else None.
    energies: list[float] | None = None
    # [B] out of distribution (service.protocol.ood): an observation coordinate more than --ood-sigma standard
    # deviations outside the training range, or, where --ood-quantile turns it on and at the card's sampler
    # defaults, the energy in either tail of the training energies; None when the flag is off.
    ood: list[bool] | None = None
    model: str
    # The version that served the request (None only from services older than the model repository).
    version: int | None = None
    timing: Timing
    id: str | None = None


class ErrorResponse(BaseModel):
    """Every error, HTTP or Zenoh: one message that says what to fix."""

    error: str
    status: int
    id: str | None = None


# ------------------------------------------------------------------------------------------ KServe v2


class InferTensor(BaseModel):
    model_config = ConfigDict(extra="allow")

    name: str
    shape: list[int]
    datatype: str
    # Row-major data, flat or nested; absent when the tensor travels as binary data after the JSON header
    # (KServe's binary tensor extension: parameters.binary_data_size bytes).
    data: list[Any] | None = None
    parameters: dict[str, Any] | None = None


class InferRequest(BaseModel):
    """KServe v2 inference request: one input tensor `obs` (FP32 [B, obs_dim]); sampler settings in `parameters`."""

    model_config = ConfigDict(extra="allow")

    id: str | None = None
    parameters: dict[str, Any] | None = None
    inputs: list[InferTensor]
    outputs: list[dict[str, Any]] | None = None


class InferResponse(BaseModel):
    model_name: str
    model_version: str | None = None
    id: str | None = None
    parameters: dict[str, Any] | None = None
    outputs: list[InferTensor]


class TensorMetadata(BaseModel):
    name: str
    datatype: str
    shape: list[int]


class ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[TensorMetadata]
    outputs: list[TensorMetadata]
