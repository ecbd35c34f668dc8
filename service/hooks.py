"""What the HTTP server (`service/server.py`) shares with the app and its routes, in a module of its own so that
neither imports the other: the ASGI scope keys a request carries, the probe paths, and the first step of a
graceful stop."""

from __future__ import annotations

from typing import TYPE_CHECKING

from fastapi import FastAPI

if TYPE_CHECKING:
    from service.repository.manager import ModelRepository

# ASGI scope key: time.monotonic() from when the request's first bytes were readable (`TurnClockSelector`; a
# deadline counts from there, not from when the handler got to it after parsing and validation).
RECEIVED_KEY = "irvs.received"
# ASGI scope key: (model name, version) of the runtime a request was routed to (the metrics label it by them).
MODEL_KEY = "irvs.model"
# ASGI scope key: the status the server itself answered a request with before closing its connection (its body
# too slow, or evicted to make room), so the metrics count that status rather than a client that left.
CLOSED_STATUS_KEY = "irvs.closed_status"
# The liveness and readiness probes: never behind the API key, and the only requests a connection taken from the
# server's probe reserve may make.
PROBE_PATHS = frozenset({"/healthz", "/readyz", "/v2/health/live", "/v2/health/ready"})


def request_stop(app: FastAPI) -> None:
    """First step of a graceful stop (SIGTERM): close intake so new work is refused while queued work finishes,
    and start the one drain deadline (--drain-timeout-s) by which everything accepted is answered."""
    repository: ModelRepository | None = getattr(app.state, "repository", None)
    if repository is not None:
        repository.begin_drain()
    channel = getattr(app.state, "zenoh", None)
    if channel is not None:
        channel.stop_intake()
