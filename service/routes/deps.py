"""Shared request dependencies: the runtime on app.state (the API key is `service.auth`'s middleware)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.runtime import Runtime


# Async dependencies: FastAPI would run plain `def` ones in a thread pool, two thread hops per request.
async def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
