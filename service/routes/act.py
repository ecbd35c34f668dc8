"""`POST /act`, `GET /v1/model` and `GET /metrics`."""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

from fastapi import APIRouter, Header, Query, Request, Response
from pydantic import TypeAdapter, ValidationError
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import ServiceError, error_json
from service.hooks import MODEL_KEY, RECEIVED_KEY
from service.protocol.keys import NAME_PATTERN
from service.protocol.sampler import SESSION_ID_SCHEMA, SessionId
from service.protocol.schemas import ActRequest, ActResponse, ErrorResponse
from service.repository.manager import ModelRepository
from service.routes.deps import RepositoryDep

# The header a client may name its warm-start session with instead of the body's `session` (the body wins).
SESSION_HEADER = "X-Session-Id"

router = APIRouter()

ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": text}
    for code, text in (
        (401, "missing or wrong API key"),
        (404, "no such model or version is served here, or none of its versions is ready"),
        (408, "the request body did not arrive within --body-timeout-s"),
        (413, "request body too large"),
        (
            422,
            "observations, sampler settings or the work they ask for cannot be served as sent (also: no `model` "
            "on a service that serves several)",
        ),
        (429, "the queue's estimated wait exceeds deadline_ms; retry after Retry-After seconds"),
        (503, "queue full, the model still loading, or shutting down; retry after Retry-After seconds"),
        (504, "deadline_ms passed before the request was served"),
    )
}


@router.post(
    "/act",
    response_model=ActResponse,
    responses=ERRORS,
    tags=["inference"],
    summary="Actions for a batch of raw observations (tilted Langevin sampling for energy models)",
)
async def act(
    body: ActRequest,
    request: Request,
    session_header: str | None = Header(
        None,
        alias=SESSION_HEADER,
        min_length=SESSION_ID_SCHEMA["minLength"],
        max_length=SESSION_ID_SCHEMA["maxLength"],
        pattern=SESSION_ID_SCHEMA["pattern"],
        description="Warm-start session id for the whole batch, as the body's `session` (the body wins).",
    ),
) -> Response:
    return await _answer(request.app.state.repository, body, session_header, request.scope, request.receive)


async def _answer(
    repository: ModelRepository, body: ActRequest, session: str | None, scope: Scope, receive: Receive
) -> Response:
    """The answer to a validated request (both paths: the route and `ActFastPath`): queued on the version its
    `model` and `version` pick (the newest ready one by default), answered by that version."""
    if session is not None and body.session is None:
        body.session = session
    received = scope.get(RECEIVED_KEY)
    runtime, job = repository.submit(body.model, body.version, lambda rt: rt.submit_act(body, received))
    scope[MODEL_KEY] = (runtime.name, runtime.version)
    # With the ASGI receive, a client that disconnects abandons its job (dropped before it runs).
    out = await runtime.wait(job, receive)
    answer = runtime.act_response(out, body.id)
    # Already a validated ActResponse: serialise it once instead of having FastAPI validate it again. A deadline
    # answer reports when it has left (the batcher's answer reserve).
    sent = None if job.deadline is None else partial(runtime.answer_sent, out.finished)
    return _SentAnswer(answer.model_dump_json(), sent)


class _SentAnswer(Response):
    """A JSON answer that calls `on_sent` once it has been handed to the socket (the deadline's answer reserve
    counts the whole way out, the send included)."""

    media_type = "application/json"

    def __init__(self, content: str, on_sent: Callable[[], None] | None) -> None:
        super().__init__(content)
        self._on_sent = on_sent

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        await super().__call__(scope, receive, send)
        if self._on_sent is not None:
            self._on_sent()


_session_id: TypeAdapter[str] = TypeAdapter(SessionId)


class ActFastPath:
    """`POST /act` without FastAPI's routing, dependency resolution and second JSON parse: the body is validated
    once (pydantic, from the JSON bytes) and answered by the route's own `_answer`. At concurrency 16 the
    framework's share of each request kept the event loop busy long enough to push answers past their
    `deadline_ms` (docs/benchmarks.md, "Deadline sampling"). A request this path does not take as sent (another
    content type, a body or session header that does not validate) goes on to the FastAPI route unchanged, so
    every error is still answered there, in one place. Sits inside the body limit and the API key check."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] != "POST" or scope["path"] != "/act":
            await self.app(scope, receive, send)
            return
        headers = dict(scope["headers"])
        message = await receive()  # the whole body: `BodyLimitMiddleware` read it and replays it in one
        body = message.get("body", b"")

        async def replay() -> Message:
            nonlocal message
            if message is not None:
                first, message = message, None
                return first
            return await receive()

        request = None
        session = headers.get(SESSION_HEADER.lower().encode())
        if (
            not message.get("more_body", False)
            and headers.get(b"content-type", b"").split(b";")[0].strip() == b"application/json"
        ):
            try:
                request = ActRequest.model_validate_json(body)
                session = None if session is None else _session_id.validate_python(session.decode("latin-1"))
            except ValidationError:
                request = None
        if request is None:
            await self.app(scope, replay, send)
            return
        try:
            response = await _answer(scope["app"].state.repository, request, session, scope, receive)
        except ServiceError as exc:
            response = error_json(exc.status, exc.message, exc.headers)
        await response(scope, receive, send)


@router.get(
    "/v1/model",
    tags=["model"],
    summary="A served model's card (the one model's, or the one `model` and `version` name)",
    responses={code: ERRORS[code] for code in (401, 404, 422, 503)},
)
async def model_card(
    repository: RepositoryDep,
    model: str | None = Query(
        None, pattern=f"^{NAME_PATTERN.pattern}$", description="the model (needed when several are served)"
    ),
    version: int | None = Query(None, ge=1, description="its version (default: the newest ready one)"),
) -> dict[str, Any]:
    return repository.runtime(model, version).model.card.model_dump(mode="json")


@router.get(
    "/metrics",
    tags=["metrics"],
    summary="Prometheus metrics (text exposition format)",
    response_class=Response,
    responses={
        200: {"content": {"text/plain; version=0.0.4; charset=utf-8": {"schema": {"type": "string"}}}},
        401: ERRORS[401],
    },
)
async def metrics(request: Request) -> Response:
    rendered = request.app.state.metrics.render()
    return Response(rendered, media_type="text/plain; version=0.0.4; charset=utf-8")
