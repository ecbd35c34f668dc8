"""The FastAPI app. `create_app` only builds it; the ONNX session, the batcher and the Zenoh session are made in
the lifespan and kept on `app.state`, and torn down there (stop intake, answer what is queued, close Zenoh)."""

from __future__ import annotations

import asyncio
import json
import logging
import re
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import numpy as np
from fastapi import APIRouter, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import compile_path
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.auth import OPEN_PATHS, ApiKeyMiddleware
from service.errors import ServiceError, error_json
from service.hooks import CLOSED_STATUS_KEY, MODEL_KEY
from service.logs import RateLimitedLog
from service.metrics import ServiceMetrics
from service.model import ServedModel
from service.protocol.errors import validation_message
from service.protocol.keys import NAME_PATTERN
from service.protocol.schemas import ErrorResponse, InferRequest
from service.repository.manager import ModelRepository, RepositorySettings
from service.routes import act, docs, health, kserve
from service.settings import ServiceSettings
from service.zenoh_channel import ZenohChannels

logger = logging.getLogger(__name__)
_errors = RateLimitedLog(logger)


def create_app(
    settings: ServiceSettings, model: ServedModel | None = None, zenoh_session: object | None = None
) -> FastAPI:
    """The app for a model repository (`--model-repository`) or one model (`--model`, a repository of one). Pass
    `model` when that one file is already loaded (the CLI checks it before any port opens) and `zenoh_session`
    when the Zenoh session is already open (the CLI opens it before the HTTP server)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        preloaded = (
            {settings.served_name: model} if model is not None and settings.model is not None else None
        )
        repository = ModelRepository(
            RepositorySettings.from_service(settings),
            settings,
            metrics=app.state.metrics,
            preloaded=preloaded,
        )
        app.state.repository = repository
        channels = None
        if not settings.no_zenoh:
            channels = ZenohChannels(repository, settings, session=zenoh_session)  # type: ignore[arg-type]
            channels.open()
        # Each version loads, is checked and warmed up before it takes requests (/readyz is 503 until then).
        await asyncio.to_thread(repository.start)
        app.state.zenoh = channels
        logger.info(
            "serving %s with max batch %d rows, max delay %.1f ms (model-control mode %s)",
            ", ".join(repository.serving()) or "no model yet",
            settings.max_batch,
            settings.max_delay_ms,
            settings.model_control_mode,
        )
        try:
            yield
        finally:
            # Order matters: no new Zenoh requests, answer everything queued (HTTP and Zenoh) by the one drain
            # deadline (503 past it), then close Zenoh.
            if channels is not None:
                channels.stop_intake()
            drained = await asyncio.to_thread(repository.stop)
            if channels is not None:
                channels.close()
            app.state.dropped = repository.dropped
            if drained:
                logger.info("stopped: every accepted request was served")
            else:
                logger.error(
                    "stopped: %d accepted requests were answered 503 at the drain deadline (%.1f s)",
                    repository.dropped,
                    settings.drain_timeout_s,
                )

    app = FastAPI(
        title="irvs-service",
        summary="Batched tilted Langevin inference for implicit (energy-based) offline RL policies.",
        lifespan=lifespan,
        # Served from the installed fastapi-offline assets (service.routes.docs): nothing from a CDN.
        docs_url=None,
        redoc_url=None,
    )
    app.state.settings = settings
    app.state.dropped = 0
    app.state.metrics = ServiceMetrics()
    app.state.repository = None
    routers = [health.router, act.router, kserve.router, docs.router]
    for router in routers:
        app.include_router(router)
    app.state.route_templates = _templates(app, routers)
    _install_error_handlers(app)
    _install_openapi(app, settings, model)
    # Added last = outermost: the metrics see every answer, 401s and 413s included; the key is checked before
    # a body is read.
    # Innermost of ours: POST /act's hot path sees the body once the limit has read it and the key was checked.
    app.add_middleware(act.ActFastPath)
    app.add_middleware(
        BodyLimitMiddleware, max_bytes=settings.max_body_bytes, timeout_s=settings.body_timeout_s
    )
    if settings.api_key is not None:
        app.add_middleware(ApiKeyMiddleware, key=settings.api_key.get_secret_value())
    app.add_middleware(MetricsMiddleware)
    return app


# ------------------------------------------------------------------------------------------------ errors


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError) -> JSONResponse:
        return error_json(exc.status, exc.message, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        return error_json(422, validation_message(list(exc.errors())))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400 and exc.detail == "There was an error parsing the body":
            # FastAPI's answer to a body that is not UTF-8: the same 422 as any other body that is not JSON.
            return error_json(422, "the request is not valid JSON (UTF-8); send a JSON object")
        return error_json(exc.status_code, str(exc.detail), getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        # With its traceback, once per 10 s for each kind: a request that fails every time must not fill the log.
        _errors(
            f"{type(exc).__name__} {request.method}",
            logging.ERROR,
            f"unexpected error on {request.method} {request.url.path}",
            exc_info=exc,
        )
        return error_json(500, "internal error while serving the request; the server log has the details")


# ---------------------------------------------------------------------------------------------- openapi


def _install_openapi(app: FastAPI, settings: ServiceSettings, model: ServedModel | None) -> None:
    """The OpenAPI document as the server behaves: the bearer scheme (required on every guarded operation when
    an API key is set), the statuses every operation can answer before its handler runs (401, and 408/413 for
    bodies), errors as ErrorResponse, the served name as the only valid {name}, the KServe request schema."""

    def openapi() -> dict:
        if app.openapi_schema is not None:
            return app.openapi_schema
        doc = FastAPI.openapi(app)
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        for kind in (ErrorResponse, InferRequest):
            schema = kind.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in schema.pop("$defs", {}).items():
                schemas.setdefault(name, sub)
            schemas.setdefault(kind.__name__, schema)
        # As served when the document is first asked for: the models with a ready version, and the one model's
        # shape when there is one.
        repository = app.state.repository
        serving = repository.serving() if repository is not None else []
        names = serving or (repository.names() if repository is not None else []) or [settings.served_name]
        names = [name for name in names if name]
        one = repository.runtime(serving[0]) if len(serving) == 1 else None
        runtime_card = model.card if model is not None else one.model.card if one is not None else None
        versions = [str(v) for v in repository.ready_versions(serving[0])] if one is not None else ["1"]
        if runtime_card is not None:
            names = (
                ["action"]
                + (["return"] if runtime_card.uses_return else [])
                + (["energy"] if runtime_card.is_energy_model else [])
            )
            schemas["ServedInferRequest"] = kserve.served_infer_schema(
                runtime_card.obs_dim, settings.max_batch, names
            )
        else:
            schemas["ServedInferRequest"] = {"$ref": "#/components/schemas/InferRequest"}
        if runtime_card is not None and "ActRequest" in schemas:
            # The served model's shape: rows of obs_dim numbers, at most --max-batch of them.
            rows = schemas["ActRequest"]["properties"]["observations"]
            rows["maxItems"] = settings.max_batch
            rows["items"]["minItems"] = rows["items"]["maxItems"] = runtime_card.obs_dim
            top = float(np.finfo(np.float32).max)
            # float32's range: the service computes in float32 (a larger number would be Inf).
            rows["items"]["items"] = {"type": "number", "minimum": -top, "maximum": top}
        _cap_int64(schemas)
        schemas.pop("HTTPValidationError", None)
        schemas.pop("ValidationError", None)
        doc["components"]["securitySchemes"] = {
            "bearer": {
                "type": "http",
                "scheme": "bearer",
                "description": "the service's --api-key (IRVS_API_KEY); health probes and docs are open",
            }
        }
        error = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorResponse"}}}
        texts = {
            401: "missing or wrong API key",
            408: "the request body did not arrive within --body-timeout-s",
            413: f"request body over {settings.max_body_bytes} bytes",
        }
        for path, operations in doc.get("paths", {}).items():
            for method, operation in operations.items():
                responses = operation.setdefault("responses", {})
                codes = [401] if path not in OPEN_PATHS and settings.api_key is not None else []
                if method in ("post", "put", "patch"):
                    codes += [408, 413]
                for code in codes:
                    responses.setdefault(str(code), {"description": texts[code], "content": error})
                if "422" in responses and "HTTPValidationError" in json.dumps(responses["422"]):
                    responses["422"] = {
                        "description": "the request cannot be served as sent",
                        "content": error,
                    }
                if path not in OPEN_PATHS and settings.api_key is not None:
                    operation["security"] = [{"bearer": []}]
                for parameter in operation.get("parameters", []):
                    if parameter.get("in") == "path" and parameter.get("name") == "name":
                        parameter["schema"] = (
                            {"type": "string", "enum": names}
                            if names
                            else {"type": "string", "pattern": f"^{NAME_PATTERN.pattern}$"}
                        )
                    if parameter.get("in") == "path" and parameter.get("name") == "model_version":
                        parameter["schema"] = {"type": "string", "enum": versions}
        app.openapi_schema = doc
        return doc

    app.openapi = openapi  # type: ignore[method-assign]


def _cap_int64(node: object) -> None:
    """A maximum of 2**63 - 1 (the seed's) is written as the double 2**63, one past what the server takes: say the
    largest double below it instead."""
    if isinstance(node, dict):
        top = node.get("maximum")
        if isinstance(top, int | float) and 2**63 - 1024 < top <= 2**63:
            node["maximum"] = 2**63 - 1024
        for value in node.values():
            _cap_int64(value)
    elif isinstance(node, list):
        for value in node:
            _cap_int64(value)


# -------------------------------------------------------------------------------------------- middleware


class BodyLimitMiddleware:
    """Refuse bodies over `max_bytes` with 413 before anything parses them (Content-Length or streamed), and
    bodies that do not arrive within `timeout_s` with 408. A POST without Content-Type is read as JSON (stock
    inference clients send none)."""

    def __init__(self, app: ASGIApp, max_bytes: int, timeout_s: float = 30.0) -> None:
        self.app, self.max_bytes, self.timeout_s = app, max_bytes, timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            await self._refuse(
                send, 413, f"request body exceeds {self.max_bytes} bytes; send fewer observations per request"
            )
            return
        if scope["method"] == "POST" and b"content-type" not in headers:
            scope["headers"] = [*scope["headers"], (b"content-type", b"application/json")]
        chunks: list[bytes] = []
        size = 0
        more = True
        deadline = asyncio.get_running_loop().time() + self.timeout_s
        while more:
            try:
                async with asyncio.timeout_at(deadline):
                    message = await receive()
            except TimeoutError:
                await self._refuse(send, 408, f"the request body did not arrive within {self.timeout_s:g} s")
                return
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._refuse(
                    send,
                    413,
                    f"request body exceeds {self.max_bytes} bytes; send fewer observations per request",
                )
                return
            chunks.append(chunk)
            more = message.get("more_body", False)
        body = b"".join(chunks)
        sent = False

        async def replay() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, send: Send, status: int, message: str) -> None:
        body = json.dumps({"error": message, "status": status}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": status,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"connection", b"close"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


# The status the metrics count a request under when its client closed the connection before any answer.
CLIENT_GONE = 499


class MetricsMiddleware:
    """Request count and latency by route template (not raw path, to bound label cardinality) and status."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        # An app that returns without answering did so because the client left (mid-body, or while its job
        # waited): nginx's 499, never a 5xx anyone could inflate by hanging up. An exception stays a 500.
        status = CLIENT_GONE

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        except BaseException:
            if status == CLIENT_GONE:
                status = 500
            raise
        finally:
            if status == CLIENT_GONE:
                # Unless the server answered it itself and closed the connection (service.server).
                status = scope.get(CLOSED_STATUS_KEY, CLIENT_GONE)
            app = scope.get("app")
            metrics = getattr(app.state, "metrics", None) if app is not None else None
            if metrics is not None:
                route = scope.get("route")
                endpoint = getattr(route, "path", None) or _route_template(app, scope)
                # The model and version that answered (set where a request was routed to one).
                model, version = scope.get(MODEL_KEY, ("", ""))
                metrics.observe_request(endpoint, status, time.perf_counter() - start, model, version)


def _route_template(app: FastAPI, scope: Scope) -> str:
    """The route template of a request answered before routing (401, 408, 413) or by a route that does not
    record itself in the scope; "unmatched" only for paths no route serves (404s), so labels stay bounded."""
    path = scope.get("path", "")
    for regex, template in getattr(app.state, "route_templates", ()):
        if regex.match(path):
            return template
    return "unmatched"


def _templates(app: FastAPI, routers: list[APIRouter]) -> list[tuple[re.Pattern[str], str]]:
    paths = [app.openapi_url or "/openapi.json"]
    paths += [route.path for router in routers for route in router.routes if hasattr(route, "path")]
    return [(compile_path(path)[0], path) for path in dict.fromkeys(paths)]
