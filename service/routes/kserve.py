"""KServe v2 (Open Inference Protocol) routes, as stock clients (tritonclient HTTP, sync and aio) speak it.

One input tensor `obs` ([B, obs_dim]; FP32, or FP16/FP64/INT32/INT64 converted); outputs `action` (FP32,
[B, act_dim]) and, when the model has them, `return` and `energy` (FP32, [B]). Sampler settings (eta_inv,
num_samples, steps, seed, select) go in the request's `parameters`, next to the protocol's standard ones:
`binary_data_output` (every output as binary data), `timeout` (microseconds: the request's deadline, as
`deadline_ms` is on /act), `priority` (accepted; one queue serves every request) and `sequence_id` (0 only: the
model is stateless). The body needs no Content-Type. The binary tensor extension works both ways: an
`Inference-Header-Content-Length` header says how long the JSON header is, and binary tensors follow it in input
order (`parameters.binary_data_size` each); outputs asked for with `parameters.binary_data` (or all of them with
`binary_data_output`) come back the same way. Also server and model metadata, model readiness (503 when not
ready), a Triton-style model config and the repository index.
"""

from __future__ import annotations

import asyncio
import json
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np
from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from pydantic import ValidationError

from service.batcher import Job
from service.errors import BadRequest, NotFound
from service.hooks import MODEL_KEY
from service.protocol.errors import validation_message
from service.protocol.keys import check_name
from service.protocol.repository import version_number
from service.protocol.sampler import SamplerSettings
from service.protocol.schemas import (
    ErrorResponse,
    InferRequest,
    InferResponse,
    ModelMetadata,
    TensorMetadata,
)
from service.repository.manager import LoadRefused, ModelRepository
from service.routes.deps import RepositoryDep
from service.runtime import Runtime

router = APIRouter(prefix="/v2", tags=["kserve-v2"])

HEADER_LENGTH = "Inference-Header-Content-Length"
EXTENSIONS = ["binary_tensor_data", "model_repository", "model_configuration"]
# Datatypes accepted for `obs` (converted to float32) and their numpy types for binary data (little-endian).
DTYPES = {"FP32": "<f4", "FP16": "<f2", "FP64": "<f8", "INT32": "<i4", "INT64": "<i8"}
# The protocol's own request parameters; everything else in `parameters` is a sampler setting.
STANDARD_PARAMETERS = {
    "binary_data_output",
    "timeout",
    "priority",
    "sequence_id",
    "sequence_start",
    "sequence_end",
}


def _errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    text = {
        401: "missing or wrong API key",
        404: "another model name",
        408: "the request did not arrive in time",
        413: "request body too large",
        422: "tensors, parameters or settings cannot be served as sent (also a body that does not split into "
        "the JSON header and binary tensors its Inference-Header-Content-Length promises)",
        429: "the queue's estimated wait exceeds the request's timeout; retry after Retry-After seconds",
        503: "not ready, queue full or shutting down; retry after Retry-After seconds",
        504: "the request's timeout passed before it was served",
    }
    return {code: {"model": ErrorResponse, "description": text[code]} for code in codes}


def _package_version() -> str:
    try:
        return version("irvs")
    except PackageNotFoundError:
        return "unknown"


def _version(name: str, model_version: str | None) -> int | None:
    """The version a path names (none or "": the newest ready one); NotFound for one that is no version."""
    if model_version in (None, ""):
        return None
    number = version_number(model_version)
    if number is None:
        raise NotFound(f"model {name!r} has no version {model_version!r}; versions are integers >= 1")
    return number


def _target(repository: ModelRepository, name: str, model_version: str | None = None) -> Runtime:
    return repository.runtime(name, _version(name, model_version))


def _output_names(runtime: Runtime) -> list[str]:
    names = ["action"]
    if runtime.model.card.uses_return:
        names.append("return")
    if runtime.model.card.is_energy_model:
        names.append("energy")
    return names


def _output_shapes(runtime: Runtime) -> dict[str, list[int]]:
    return {"action": [-1, runtime.model.card.act_dim], "return": [-1], "energy": [-1]}


@router.get("", summary="Server metadata", responses=_errors(401))
async def server_metadata() -> dict:
    return {"name": "irvs-service", "version": _package_version(), "extensions": EXTENSIONS}


def _metadata(runtime: Runtime, versions: list[int]) -> ModelMetadata:
    card = runtime.model.card
    shapes = _output_shapes(runtime)
    return ModelMetadata(
        name=runtime.name,
        versions=[str(v) for v in versions],
        platform=f"irvs-{card.algorithm}",
        inputs=[TensorMetadata(name="obs", datatype="FP32", shape=[-1, card.obs_dim])],
        outputs=[TensorMetadata(name=n, datatype="FP32", shape=shapes[n]) for n in _output_names(runtime)],
    )


@router.get(
    "/models/{name}", response_model=ModelMetadata, summary="Model metadata", responses=_errors(401, 404, 503)
)
async def model_metadata(name: str, repository: RepositoryDep) -> ModelMetadata:
    return _metadata(_target(repository, name), repository.ready_versions(name))


@router.get(
    "/models/{name}/versions/{model_version}",
    response_model=ModelMetadata,
    summary="Model metadata (one version)",
    responses=_errors(401, 404, 503),
)
async def model_version_metadata(name: str, model_version: str, repository: RepositoryDep) -> ModelMetadata:
    runtime = _target(repository, name, model_version)
    return _metadata(runtime, [runtime.version])


def _ready(repository: ModelRepository, name: str, model_version: str | None = None) -> JSONResponse:
    """200 when that model (its newest ready version, or the version named) takes requests now, else 503; 404
    for a model the repository does not hold."""
    version = _version(name, model_version)
    if name not in repository.names():
        raise NotFound(f"model {name!r} is not in this service's repository")
    ok, why = repository.readiness(name, version)
    body: dict[str, Any] = {"name": name, "ready": ok}
    if version is not None:
        body["version"] = str(version)
    if not ok:
        body["reason"] = why
    return JSONResponse(body, status_code=200 if ok else 503)


@router.get(
    "/models/{name}/ready", summary="Model readiness (503 while not ready)", responses=_errors(401, 404, 503)
)
async def model_ready(name: str, repository: RepositoryDep) -> JSONResponse:
    return _ready(repository, name)


@router.get(
    "/models/{name}/versions/{model_version}/ready",
    summary="Model readiness, one version (503 while not ready)",
    responses=_errors(401, 404, 503),
)
async def model_version_ready(name: str, model_version: str, repository: RepositoryDep) -> JSONResponse:
    return _ready(repository, name, model_version)


def _config(repository: ModelRepository, runtime: Runtime) -> dict[str, Any]:
    shapes = _output_shapes(runtime)
    settings = runtime.settings
    return {
        "name": runtime.name,
        "platform": _metadata(runtime, [runtime.version]).platform,
        "backend": "irvs",
        "version_policy": repository.version_policy(runtime.name).to_triton(),
        "dynamic_batching": {
            "max_queue_delay_microseconds": round(settings.max_delay_ms * 1000),
            "default_queue_policy": {"max_queue_size": settings.queue_limit},
        },
        # Shapes carry the batch axis themselves (no implicit batch dimension).
        "max_batch_size": 0,
        "input": [{"name": "obs", "data_type": "TYPE_FP32", "dims": [-1, runtime.model.card.obs_dim]}],
        "output": [{"name": n, "data_type": "TYPE_FP32", "dims": shapes[n]} for n in _output_names(runtime)],
        "parameters": {
            "max_batch_rows": {"string_value": str(settings.max_batch)},
            "max_work_gflop": {"string_value": f"{settings.max_work_gflop:g}"},
            "max_work_s": {"string_value": f"{settings.max_work_s:g}"},
            "max_queued_work_s": {"string_value": f"{settings.max_queued_work_s:g}"},
            "sampler_settings": {"string_value": ", ".join(SamplerSettings.model_fields)},
        },
    }


@router.get(
    "/models/{name}/config", summary="Model configuration (Triton style)", responses=_errors(401, 404, 503)
)
async def model_config(name: str, repository: RepositoryDep) -> dict[str, Any]:
    return _config(repository, _target(repository, name))


@router.get(
    "/models/{name}/versions/{model_version}/config",
    summary="Model configuration, one version",
    responses=_errors(401, 404, 503),
)
async def model_version_config(name: str, model_version: str, repository: RepositoryDep) -> dict[str, Any]:
    return _config(repository, _target(repository, name, model_version))


LOAD_REFUSED = (
    "the call cannot be done: model-control mode none, a model not in the repository, or no version of it "
    "loaded (the message says why; the repository index has each version's reason)"
)


async def _json_body(request: Request) -> dict[str, Any]:
    """A repository call's body: empty (as tritonclient sends for the index) or a JSON object."""
    body = await request.body()
    if not body.strip():
        return {}
    try:
        raw = json.loads(body)
    except (ValueError, RecursionError):
        raise BadRequest(
            "the request body is not valid JSON (UTF-8); send a JSON object or nothing"
        ) from None
    if not isinstance(raw, dict):
        raise BadRequest("the request body must be a JSON object")
    return raw


@router.post(
    "/repository/index",
    summary="Model repository index: every model and version with its state (READY, UNAVAILABLE, LOADING, "
    "UNLOADING) and the reason",
    responses=_errors(401, 422),
)
async def repository_index(request: Request, repository: RepositoryDep) -> list[dict[str, str]]:
    body = await _json_body(request)
    ready = body.get("ready", False)
    if set(body) - {"ready"} or not isinstance(ready, bool):
        raise BadRequest("the index request may hold only 'ready' (true: READY versions only)")
    return [row.index_entry() for row in repository.index(ready_only=ready)]


def _load_config(body: dict[str, Any]) -> str | None:
    parameters = body.get("parameters") or {}
    if set(body) - {"parameters"} or not isinstance(parameters, dict):
        raise BadRequest(
            "a load request may hold only 'parameters' (with 'config': Triton's JSON model configuration)"
        )
    files = sorted(key for key in parameters if key.startswith("file:"))
    if files:
        raise LoadRefused(
            f"model files cannot be sent with a load call ({files[0]}); put them in the repository "
            "(`trainer export --repository DIR --name NAME`) and load by name"
        )
    unknown = sorted(set(parameters) - {"config"})
    if unknown:
        raise BadRequest(f"unknown load parameters {unknown}; a load call takes 'config'")
    config = parameters.get("config")
    if config is not None and not isinstance(config, str):
        raise BadRequest("parameters.config must be a string holding the model configuration as JSON")
    return config


@router.post(
    "/repository/models/{name}/load",
    summary="Load or reload a model from the repository: every version its policy names is loaded, checked and "
    "warmed up, then takes requests; versions it no longer names answer what they accepted, then unload",
    responses={**_errors(401, 422, 503), 409: {"model": ErrorResponse, "description": LOAD_REFUSED}},
)
async def repository_load(name: str, request: Request, repository: RepositoryDep) -> Response:
    check = _named(name)
    config = _load_config(await _json_body(request))
    await asyncio.to_thread(repository.load, check, config)
    return Response(status_code=200)


@router.post(
    "/repository/models/{name}/unload",
    summary="Unload a model: it takes no new requests at once; each version answers what it accepted, then "
    "unloads (in mode poll it stays unloaded until a load call names it)",
    responses={**_errors(401, 422, 503), 409: {"model": ErrorResponse, "description": LOAD_REFUSED}},
)
async def repository_unload(name: str, request: Request, repository: RepositoryDep) -> Response:
    check = _named(name)
    body = await _json_body(request)
    parameters = body.get("parameters") or {}
    if (
        set(body) - {"parameters"}
        or not isinstance(parameters, dict)
        or set(parameters) - {"unload_dependents"}
    ):
        raise BadRequest("an unload request may hold only parameters.unload_dependents")
    await asyncio.to_thread(repository.unload, check)
    return Response(status_code=200)


def _named(name: str) -> str:
    try:
        return check_name(name)
    except ValueError as exc:
        raise BadRequest(str(exc)) from None


# ------------------------------------------------------------------------------------------------ infer

# The largest magnitude a float32 holds: observations past it cannot be represented.
FLOAT32_MAX = float(np.finfo(np.float32).max)


def served_infer_schema(obs_dim: int, max_rows: int, outputs: list[str]) -> dict[str, Any]:
    """The JSON schema of an inference request this model serves, as exact as JSON schema allows: one `obs`
    tensor of shape [B, obs_dim] (B from 1 to the max batch) carrying B * obs_dim finite float32 numbers, the
    sampler settings and standard parameters, outputs by name."""
    number = {"type": "number", "minimum": -FLOAT32_MAX, "maximum": FLOAT32_MAX}
    tensors = [
        {
            "type": "object",
            "required": ["name", "shape", "datatype", "data"],
            "properties": {
                "name": {"const": "obs"},
                "shape": {"const": [rows, obs_dim]},
                "datatype": {"enum": ["FP32", "FP64"]},
                "data": {
                    "type": "array",
                    "items": number,
                    "minItems": rows * obs_dim,
                    "maxItems": rows * obs_dim,
                },
            },
        }
        for rows in range(1, max_rows + 1)
    ]
    sampler = SamplerSettings.model_json_schema()
    parameters = {
        "type": ["object", "null"],
        "additionalProperties": False,
        "properties": {
            **sampler["properties"],
            "binary_data_output": {"type": ["boolean", "null"]},
            "timeout": {
                "type": ["integer", "null"],
                "minimum": 1,
                "maximum": 3_600_000_000,
                "description": "deadline in microseconds (at most one hour)",
            },
            "priority": {"type": ["integer", "null"], "minimum": 0},
        },
    }
    return {
        "type": "object",
        "required": ["inputs"],
        "properties": {
            "id": {"type": ["string", "null"]},
            "parameters": parameters,
            "inputs": {"type": "array", "minItems": 1, "maxItems": 1, "items": {"oneOf": tensors}},
            "outputs": {
                "type": ["array", "null"],
                "items": {
                    "type": "object",
                    "required": ["name"],
                    "properties": {
                        "name": {"enum": outputs},
                        "parameters": {
                            "type": ["object", "null"],
                            "properties": {"binary_data": {"type": "boolean"}},
                        },
                    },
                },
            },
        },
    }


def _split_body(body: bytes, header_length: str | None) -> tuple[bytes, bytes]:
    if header_length is None:
        return body, b""
    if not header_length.isdigit() or int(header_length) > len(body):
        raise BadRequest(
            f"{HEADER_LENGTH} must be the byte length of the JSON header, at most the body's {len(body)} bytes; "
            f"got {header_length!r}"
        )
    cut = int(header_length)
    return body[:cut], body[cut:]


def _parse_header(header: bytes) -> InferRequest:
    try:
        raw = json.loads(header)
    except (ValueError, RecursionError):
        raise BadRequest("the inference request is not valid JSON (UTF-8); send a JSON object") from None
    if not isinstance(raw, dict):
        raise BadRequest("the inference request must be a JSON object with an 'inputs' list")
    try:
        return InferRequest.model_validate(raw)
    except ValidationError as exc:
        raise BadRequest(validation_message(list(exc.errors()), InferRequest)) from None


def _settings(parameters: dict[str, Any]) -> tuple[SamplerSettings, float | None]:
    sequence = parameters.get("sequence_id", 0)
    if sequence not in (0, "", None):
        raise BadRequest("parameters.sequence_id: this model is stateless; send no sequence_id (or 0)")
    deadline_ms = None
    timeout_us = parameters.get("timeout")
    if timeout_us is not None:
        if isinstance(timeout_us, bool) or not isinstance(timeout_us, int | float) or timeout_us <= 0:
            raise BadRequest(
                f"parameters.timeout must be a positive number of microseconds, got {timeout_us!r}"
            )
        deadline_ms = timeout_us / 1000.0
    if not isinstance(parameters.get("binary_data_output") or False, bool):
        raise BadRequest("parameters.binary_data_output must be true or false")
    priority = parameters.get("priority") or 0
    if isinstance(priority, bool) or not isinstance(priority, int | float) or priority < 0 or priority % 1:
        raise BadRequest(f"parameters.priority must be an integer >= 0, got {priority!r}")
    sampler = {k: v for k, v in parameters.items() if k not in STANDARD_PARAMETERS}
    try:
        return SamplerSettings.model_validate(sampler), deadline_ms
    except ValidationError as exc:
        raise BadRequest(validation_message(list(exc.errors()), SamplerSettings, ("parameters",))) from None


def _observations(runtime: Runtime, request: InferRequest, binary: bytes) -> np.ndarray:
    tensors = {t.name: t for t in request.inputs}
    if "obs" not in tensors or len(tensors) != len(request.inputs) or len(tensors) > 1:
        raise BadRequest(
            f"the request needs one input tensor named 'obs', got {[t.name for t in request.inputs]}"
        )
    tensor = tensors["obs"]
    datatype = tensor.datatype.upper()
    if datatype not in DTYPES:
        raise BadRequest(
            f"input 'obs' must have a numeric datatype ({', '.join(DTYPES)}), got {tensor.datatype}"
        )
    dim, most = runtime.model.card.obs_dim, runtime.settings.max_batch
    # Bounds checked on Python ints before anything multiplies them: numpy's int64 product wraps (2**32 x 2**32
    # is 0), which let an empty `data` pass the count check below.
    if len(tensor.shape) != 2 or tensor.shape[1] != dim or not 1 <= tensor.shape[0] <= most:
        raise BadRequest(
            f"input 'obs' must have shape [B, {dim}] with B from 1 to {most} (max batch), got {tensor.shape}"
        )
    count = tensor.shape[0] * dim
    size = (tensor.parameters or {}).get("binary_data_size")
    if size is not None:
        itemsize = np.dtype(DTYPES[datatype]).itemsize
        if not isinstance(size, int) or size != len(binary) or size != count * itemsize:
            raise BadRequest(
                f"input 'obs' has binary_data_size {size!r} but the body carries {len(binary)} bytes after the "
                f"header and shape {tensor.shape} of {datatype} needs {count * itemsize}"
            )
        flat = np.frombuffer(binary, dtype=DTYPES[datatype]).astype(np.float64)
    else:
        if binary:
            raise BadRequest(f"{len(binary)} bytes follow the JSON header but no input has binary_data_size")
        if tensor.data is None:
            raise BadRequest("input 'obs' has neither data nor parameters.binary_data_size")
        if _holds_bool(tensor.data):
            raise BadRequest("input 'obs' data must be numbers (true/false are not)")
        try:
            flat = np.asarray(tensor.data, dtype=np.float64).reshape(-1)
        except (ValueError, TypeError, OverflowError):
            raise BadRequest("input 'obs' data must be a (flat or nested) list of numbers") from None
    if flat.size != count:
        raise BadRequest(
            f"input 'obs' has shape {tensor.shape} ({count} values) but carries {flat.size} values"
        )
    return runtime.observations(flat.reshape(tensor.shape))


def _holds_bool(data: list[Any]) -> bool:
    stack = [data]
    while stack:
        for item in stack.pop():
            if isinstance(item, bool):
                return True
            if isinstance(item, list):
                stack.append(item)
    return False


def _wanted(runtime: Runtime, request: InferRequest, binary_default: bool) -> list[tuple[str, bool]]:
    names = _output_names(runtime)
    if not request.outputs:
        return [(n, binary_default) for n in names]
    wanted = []
    for spec in request.outputs:
        name = spec.get("name")
        if not isinstance(name, str) or name not in names:
            raise BadRequest(f"unknown output {name!r}; this model has {names}")
        parameters = spec.get("parameters")
        parameters = {} if parameters is None else parameters
        flag = parameters.get("binary_data", binary_default) if isinstance(parameters, dict) else None
        if not isinstance(flag, bool):
            raise BadRequest(
                f"outputs[{name!r}].parameters must be an object whose binary_data is true or false"
            )
        wanted.append((name, flag))
    return wanted


@router.post(
    "/models/{name}/infer",
    response_model=InferResponse,
    summary="Inference (KServe v2, JSON or binary tensors)",
    responses={
        **_errors(401, 404, 408, 413, 422, 429, 503, 504),
        200: {
            "description": "the outputs (JSON, or a JSON header followed by binary tensors)",
            "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
        },
    },
    description="The body is the JSON request below; with the binary tensor extension it is that JSON header "
    "followed by the raw little-endian tensor bytes, and the Inference-Header-Content-Length header gives the "
    "JSON header's length (any Content-Type, or none).",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ServedInferRequest"}}},
        }
    },
)
async def infer(name: str, request: Request, repository: RepositoryDep) -> Response:
    return await _infer(request, repository, name, None)


@router.post(
    "/models/{name}/versions/{model_version}/infer",
    response_model=InferResponse,
    summary="Inference, one version",
    responses={
        **_errors(401, 404, 408, 413, 422, 429, 503, 504),
        200: {
            "description": "the outputs (JSON, or a JSON header followed by binary tensors)",
            "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
        },
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ServedInferRequest"}}},
        }
    },
)
async def infer_version(
    name: str, model_version: str, request: Request, repository: RepositoryDep
) -> Response:
    return await _infer(request, repository, name, _version(name, model_version))


async def _infer(request: Request, repository: ModelRepository, name: str, version: int | None) -> Response:
    header, binary = _split_body(await request.body(), request.headers.get(HEADER_LENGTH))
    infer_request = _parse_header(header)
    parameters = infer_request.parameters or {}
    settings, deadline_ms = _settings(parameters)
    binary_default = bool(parameters.get("binary_data_output") or False)

    def queue(runtime: Runtime) -> tuple[list[tuple[str, bool]], Job]:
        # Outputs and the shape check are the chosen version's; it takes the job before the routes can change.
        wanted = _wanted(runtime, infer_request, binary_default)
        obs = _observations(runtime, infer_request, binary)
        return wanted, runtime.submit(obs, settings, deadline_ms=deadline_ms)

    runtime, (wanted, job) = repository.submit(name, version, queue)
    request.scope[MODEL_KEY] = (runtime.name, runtime.version)
    out = await runtime.wait(job, request.receive)
    result = runtime.checked(out.result)
    values = {"action": result.actions, "return": result.returns, "energy": result.energies}
    outputs: list[dict[str, Any]] = []
    blobs: list[bytes] = []
    for output, as_binary in wanted:
        array = np.ascontiguousarray(values[output], dtype="<f4")
        tensor = {"name": output, "shape": list(array.shape), "datatype": "FP32"}
        if as_binary:
            blob = array.tobytes()
            tensor["parameters"] = {"binary_data_size": len(blob)}
            blobs.append(blob)
        else:
            tensor["data"] = array.reshape(-1).tolist()
        outputs.append(tensor)
    answer = {
        "model_name": runtime.name,
        "model_version": str(runtime.version),
        "parameters": {
            "queue_ms": round(1000 * out.queue_s, 3),
            "sampler_ms": round(1000 * out.sampler_s, 3),
        },
        "outputs": outputs,
    }
    if infer_request.id is not None:
        answer["id"] = infer_request.id
    head = json.dumps(answer, allow_nan=False).encode()
    if not blobs:
        return Response(head, media_type="application/json")
    return Response(
        b"".join([head, *blobs]),
        media_type="application/octet-stream",
        headers={HEADER_LENGTH: str(len(head))},
    )
