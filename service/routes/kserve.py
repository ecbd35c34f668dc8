"""KServe v2 (Open Inference Protocol) routes, so standard inference clients can call the service.

One input tensor `obs` (FP32, [B, obs_dim]); outputs `action` (FP32, [B, act_dim]) and, when the model has them,
`return` and `energy` (FP32, [B]). Sampler settings (eta_inv, num_samples, steps, seed, select) go in the
request's `parameters`.
"""

from __future__ import annotations

import asyncio
from importlib.metadata import PackageNotFoundError, version

import numpy as np
from fastapi import APIRouter
from pydantic import ValidationError

from service.errors import BadRequest, NotFound
from service.protocol.errors import validation_message
from service.protocol.sampler import SamplerSettings
from service.protocol.schemas import (
    InferRequest,
    InferResponse,
    InferTensor,
    ModelMetadata,
    TensorMetadata,
)
from service.routes.deps import RuntimeDep
from service.runtime import Runtime

router = APIRouter(prefix="/v2", tags=["kserve-v2"])

MODEL_VERSION = "1"


def _package_version() -> str:
    try:
        return version("irvs")
    except PackageNotFoundError:
        return "unknown"


def _check_name(runtime: Runtime, name: str) -> None:
    if name != runtime.name:
        raise NotFound(f"model {name!r} is not served here; this service serves {runtime.name!r}")


def _output_names(runtime: Runtime) -> list[str]:
    names = ["action"]
    if runtime.model.card.uses_return:
        names.append("return")
    if runtime.model.card.is_energy_model:
        names.append("energy")
    return names


@router.get("", summary="Server metadata")
async def server_metadata() -> dict:
    return {"name": "irvs-service", "version": _package_version(), "extensions": []}


@router.get("/models/{name}", response_model=ModelMetadata, summary="Model metadata")
async def model_metadata(name: str, runtime: RuntimeDep) -> ModelMetadata:
    _check_name(runtime, name)
    card = runtime.model.card
    shapes = {"action": [-1, card.act_dim], "return": [-1], "energy": [-1]}
    return ModelMetadata(
        name=runtime.name,
        versions=[MODEL_VERSION],
        platform=f"irvs-{card.algorithm}",
        inputs=[TensorMetadata(name="obs", datatype="FP32", shape=[-1, card.obs_dim])],
        outputs=[TensorMetadata(name=n, datatype="FP32", shape=shapes[n]) for n in _output_names(runtime)],
    )


@router.get("/models/{name}/ready", summary="Model readiness")
async def model_ready(name: str, runtime: RuntimeDep) -> dict:
    _check_name(runtime, name)
    return {"name": runtime.name, "ready": runtime.ready and runtime.batcher.accepting}


def _observations(runtime: Runtime, request: InferRequest) -> np.ndarray:
    tensors = {t.name: t for t in request.inputs}
    if "obs" not in tensors:
        raise BadRequest(f"the request needs an input tensor named 'obs', got {sorted(tensors) or 'none'}")
    tensor = tensors["obs"]
    if tensor.datatype.upper() != "FP32":
        raise BadRequest(f"input 'obs' must have datatype FP32, got {tensor.datatype}")
    try:
        flat = np.asarray(tensor.data, dtype=np.float32).reshape(-1)
    except (ValueError, TypeError):
        raise BadRequest("input 'obs' data must be a (flat or nested) list of numbers") from None
    if int(np.prod(tensor.shape)) != flat.size or len(tensor.shape) != 2:
        raise BadRequest(
            f"input 'obs' must have shape [B, {runtime.model.card.obs_dim}] with B*obs_dim data values, got shape "
            f"{tensor.shape} and {flat.size} values"
        )
    return runtime.observations(flat.reshape(tensor.shape))


@router.post("/models/{name}/infer", response_model=InferResponse, summary="Inference (KServe v2)")
async def infer(name: str, request: InferRequest, runtime: RuntimeDep) -> InferResponse:
    _check_name(runtime, name)
    try:
        overrides = SamplerSettings.model_validate(request.parameters or {})
    except ValidationError as exc:
        raise BadRequest(validation_message(list(exc.errors()), SamplerSettings, ("parameters",))) from None
    wanted = [o.get("name") for o in request.outputs] if request.outputs else _output_names(runtime)
    unknown = [n for n in wanted if n not in _output_names(runtime)]
    if unknown:
        raise BadRequest(f"unknown outputs {unknown}; this model has {_output_names(runtime)}")
    obs = _observations(runtime, request)
    out = await asyncio.wrap_future(runtime.submit(obs, overrides))
    result = out.result
    values = {"action": result.actions, "return": result.returns, "energy": result.energies}
    outputs = [
        InferTensor(name=n, shape=list(values[n].shape), datatype="FP32", data=values[n].reshape(-1).tolist())
        for n in wanted
    ]
    return InferResponse(
        model_name=runtime.name,
        model_version=MODEL_VERSION,
        id=request.id,
        parameters={"queue_ms": round(1000 * out.queue_s, 3), "sampler_ms": round(1000 * out.sampler_s, 3)},
        outputs=outputs,
    )
