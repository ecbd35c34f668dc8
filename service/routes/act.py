"""`POST /act`, `GET /v1/model` and `GET /metrics`."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Header, Request, Response

from service.protocol.sampler import SESSION_ID_SCHEMA
from service.protocol.schemas import ActRequest, ActResponse, ErrorResponse
from service.routes.deps import RuntimeDep
from service.server import RECEIVED_KEY

# The header a client may name its warm-start session with instead of the body's `session` (the body wins).
SESSION_HEADER = "X-Session-Id"

router = APIRouter()

ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse, "description": text}
    for code, text in (
        (401, "missing or wrong API key"),
        (408, "the request body did not arrive within --body-timeout-s"),
        (413, "request body too large"),
        (422, "observations, sampler settings or the work they ask for cannot be served as sent"),
        (429, "the queue's estimated wait exceeds deadline_ms; retry after Retry-After seconds"),
        (503, "queue full or shutting down; retry after Retry-After seconds"),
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
    if session_header is not None and body.session is None:
        body.session = session_header
    # The runtime straight from app.state: the hot path skips dependency resolution.
    # With the ASGI receive, a client that disconnects abandons its job (dropped before it runs).
    received = request.scope.get(RECEIVED_KEY)
    answer = await request.app.state.runtime.act(body, request.receive, received)
    # Already a validated ActResponse: serialise it once instead of having FastAPI validate it again.
    return Response(answer.model_dump_json(), media_type="application/json")


@router.get("/v1/model", tags=["model"], summary="The served model's card", responses={401: ERRORS[401]})
async def model_card(runtime: RuntimeDep) -> dict[str, Any]:
    return runtime.model.card.model_dump(mode="json")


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
async def metrics(runtime: RuntimeDep) -> Response:
    return Response(runtime.metrics.render(), media_type="text/plain; version=0.0.4; charset=utf-8")
