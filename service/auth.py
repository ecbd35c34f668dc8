"""The API key: with `--api-key`, every request but the health probes needs `Authorization: Bearer KEY`.

A middleware rather than a per-route dependency: it denies by default (a route added later is guarded without
anyone remembering to), it refuses before the body is read, and it keeps dependency resolution off the /act hot
path.
"""

from __future__ import annotations

import hmac
import json

from starlette.types import ASGIApp, Receive, Scope, Send

from service.hooks import PROBE_PATHS

# Liveness and readiness probes, and the API docs, answer without a key (orchestrators probe without one).
OPEN_PATHS = PROBE_PATHS | frozenset(
    {
        "/docs",
        "/docs/oauth2-redirect",
        "/redoc",
        "/openapi.json",
    }
)
# The docs pages' scripts and styles (service.routes.docs).
OPEN_PREFIXES = ("/docs/assets/",)


class ApiKeyMiddleware:
    def __init__(self, app: ASGIApp, key: str) -> None:
        self.app = app
        self._key = key.encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in OPEN_PATHS or scope["path"].startswith(OPEN_PREFIXES):
            await self.app(scope, receive, send)
            return
        header = next((v for k, v in scope["headers"] if k == b"authorization"), None)
        scheme, _, token = (header or b"").partition(b" ")
        if scheme.lower() == b"bearer" and hmac.compare_digest(token.strip(), self._key):
            await self.app(scope, receive, send)
            return
        message = (
            "this endpoint needs an API key: send the header 'Authorization: Bearer <key>'"
            if header is None
            else "the API key in the Authorization header is not valid"
        )
        body = json.dumps({"error": message, "status": 401}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 401,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"www-authenticate", b"Bearer"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})
