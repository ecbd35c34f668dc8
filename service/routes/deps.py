"""Shared request dependencies: the runtime on app.state and the API-key check."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request

from service.errors import Unauthorized
from service.runtime import Runtime


# Async dependencies: FastAPI would run plain `def` ones in a thread pool, two thread hops per request.
async def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


async def require_api_key(request: Request) -> None:
    """With an API key configured, refuse requests without `Authorization: Bearer KEY` (401)."""
    key = request.app.state.settings.api_key
    if key is None:
        return
    header = request.headers.get("authorization", "")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(
        token.strip().encode(), key.get_secret_value().encode()
    ):
        raise Unauthorized(
            "this endpoint needs an API key: send the header 'Authorization: Bearer <key>'"
            if not header
            else "the API key in the Authorization header is not valid"
        )


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
