"""Liveness and readiness probes (never behind the API key)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service.routes.deps import RepositoryDep

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="The process is alive and its event loop answers")
async def healthz() -> dict[str, str]:
    return {"status": "alive"}


@router.get(
    "/readyz",
    summary="Every model with a ready version is loaded, warmed up, open for requests and within "
    "--max-queue-wait-s of estimated queue wait (at least one model)",
    responses={
        503: {
            "description": "loading, draining, busy, or no model ready (the status says which)",
            "content": {
                "application/json": {
                    "schema": {
                        "type": "object",
                        "properties": {
                            "status": {"type": "string"},
                            "model": {"type": "string"},
                            "models": {"type": "array", "items": {"type": "string"}},
                        },
                    }
                }
            },
        }
    },
)
async def readyz(repository: RepositoryDep) -> JSONResponse:
    ok, why = repository.readiness()
    serving = repository.serving()
    # `model`: the one served model's name (a service of one, as before the repository); `models`: all of them.
    body = {
        "status": "ready" if ok else why,
        "model": serving[0] if len(serving) == 1 else "",
        "models": serving,
    }
    return JSONResponse(body, status_code=200 if ok else 503)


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
async def v2_ready(repository: RepositoryDep) -> JSONResponse:
    ok, _ = repository.readiness()
    return JSONResponse({"ready": ok}, status_code=200 if ok else 503)
