"""Shared request dependencies: the model repository on app.state (the API key is `service.auth`'s middleware)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.repository.manager import ModelRepository


# Async dependencies: FastAPI would run plain `def` ones in a thread pool, two thread hops per request.
async def get_repository(request: Request) -> ModelRepository:
    return request.app.state.repository


RepositoryDep = Annotated[ModelRepository, Depends(get_repository)]
