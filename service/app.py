"""The FastAPI app. `create_app` only builds it; the ONNX session, the batcher and the Zenoh session are made in
the lifespan and kept on `app.state`, and torn down there (stop intake, answer what is queued, close Zenoh)."""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.auth import ApiKeyMiddleware
from service.errors import ServiceError
from service.model import ServedModel, load_model
from service.protocol.errors import validation_message
from service.routes import act, health, kserve
from service.runtime import Runtime
from service.settings import ServiceSettings

logger = logging.getLogger(__name__)


def create_app(settings: ServiceSettings, model: ServedModel | None = None) -> FastAPI:
    """The app for one model. Pass `model` when it is already loaded (the CLI checks it before any port opens)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        served = model if model is not None else load_model(settings.model, threads=settings.threads)
        runtime = Runtime(served, settings)
        app.state.runtime = runtime
        runtime.start()
        channel = None
        if not settings.no_zenoh:
            from service.zenoh_channel import ZenohChannel

            channel = ZenohChannel(runtime, listen=settings.zenoh_listen, connect=settings.zenoh_connect)
            channel.start()
        app.state.zenoh = channel
        logger.info(
            "serving %s (%s) with max batch %d rows, max delay %.1f ms",
            runtime.name,
            served.card.algorithm,
            settings.max_batch,
            settings.max_delay_ms,
        )
        try:
            yield
        finally:
            # Order matters: no new Zenoh requests, answer everything queued (HTTP and Zenoh), then close Zenoh.
            if channel is not None:
                channel.stop_intake()
            drained = await asyncio.to_thread(runtime.stop)
            if channel is not None:
                channel.close()
            logger.info("stopped %s (%s)", runtime.name, "drained" if drained else "drain timed out")

    app = FastAPI(
        title="irvs-service",
        summary="Batched tilted Langevin inference for implicit (energy-based) offline RL policies.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.include_router(health.router)
    app.include_router(act.router)
    app.include_router(kserve.router)
    _install_error_handlers(app)
    # Added last = outermost: the metrics see every answer, 401s and 413s included; the key is checked before
    # a body is read.
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    if settings.api_key is not None:
        app.add_middleware(ApiKeyMiddleware, key=settings.api_key.get_secret_value())
    app.add_middleware(MetricsMiddleware)
    return app


def request_stop(app: FastAPI) -> None:
    """First step of a graceful stop (SIGTERM): close intake so new work is refused while queued work finishes."""
    runtime: Runtime | None = getattr(app.state, "runtime", None)
    if runtime is not None:
        runtime.ready = False
    channel = getattr(app.state, "zenoh", None)
    if channel is not None:
        channel.stop_intake()


# ------------------------------------------------------------------------------------------------ errors


def error_json(status: int, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": message, "status": status}, status_code=status, headers=headers)


def _install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, exc: ServiceError) -> JSONResponse:
        return error_json(exc.status, exc.message, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        return error_json(422, validation_message(list(exc.errors())))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return error_json(exc.status_code, str(exc.detail), getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        logger.exception("unexpected error on %s %s", request.method, request.url.path)
        return error_json(500, "internal error while serving the request; the server log has the details")


# -------------------------------------------------------------------------------------------- middleware


class BodyLimitMiddleware:
    """Refuse bodies over `max_bytes` with 413 before anything parses them (Content-Length or streamed)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            await self._refuse(send)
            return
        chunks: list[bytes] = []
        size = 0
        more = True
        while more:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                await self._refuse(send)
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

    async def _refuse(self, send: Send) -> None:
        body = json.dumps(
            {
                "error": f"request body exceeds {self.max_bytes} bytes; send fewer observations per request",
                "status": 413,
            }
        ).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"connection", b"close"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


class MetricsMiddleware:
    """Request count and latency by route template (not raw path, to bound label cardinality) and status."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            runtime = getattr(scope["app"].state, "runtime", None) if "app" in scope else None
            if runtime is not None:
                route = scope.get("route")
                endpoint = getattr(route, "path", None) or "unmatched"
                runtime.metrics.observe_request(endpoint, status, time.perf_counter() - start)
