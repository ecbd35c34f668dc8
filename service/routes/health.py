"""Liveness and readiness probes (never behind the API key)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service.routes.deps import RuntimeDep

router = APIRouter(tags=["health"])


def _ready_response(runtime) -> JSONResponse:
    ok, why = runtime.readiness()
    if ok:
        return JSONResponse({"status": "ready", "model": runtime.name})
    return JSONResponse({"status": why, "model": runtime.name}, status_code=503)


@router.get("/healthz", summary="The process is alive and its event loop answers")
async def healthz() -> dict[str, str]:
    return {"status": "alive"}


@router.get(
    "/readyz",
    summary="The model is loaded, a warm-up call is done, intake is open and the queue's estimated wait is "
    "within --max-queue-wait-s",
    responses={
        503: {
            "description": "warming up, draining, or busy (the status says which)",
            "content": {
                "application/json": {
                    "schema": {
                        "type": "object",
                        "properties": {"status": {"type": "string"}, "model": {"type": "string"}},
                    }
                }
            },
        }
    },
)
async def readyz(runtime: RuntimeDep) -> JSONResponse:
    return _ready_response(runtime)


@router.get("/v2/health/live", summary="KServe v2 liveness")
async def v2_live() -> dict[str, bool]:
    return {"live": True}


@router.get(
    "/v2/health/ready",
    summary="KServe v2 readiness",
    responses={
        503: {
            "description": "not ready",
            "content": {
                "application/json": {
                    "schema": {"type": "object", "properties": {"ready": {"type": "boolean"}}}
                }
            },
        }
    },
)
async def v2_ready(runtime: RuntimeDep) -> JSONResponse:
    ok, _ = runtime.readiness()
    return JSONResponse({"ready": ok}, status_code=200 if ok else 503)
