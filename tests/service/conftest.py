"""Live servers for the service tests: real uvicorn on a free loopback port, in a thread of the test process."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.app import create_app
from service.probes import ProbeListener
from service.server import Server, server_config
from service.settings import ServiceSettings
from tests.loopback import loopback_client

# Limits that only guard against a hang (a loaded machine may take a while to answer).
LIMIT_S = 180.0


def zenoh_get(session: Any, key: str, payload: str | bytes | None = None) -> list:
    """The replies to one Zenoh query; none at all means the service's queryable has not reached this fresh
    session yet, so it asks again (for up to LIMIT_S)."""
    end = time.monotonic() + LIMIT_S
    while True:
        replies = list(session.get(key, payload=payload, timeout=LIMIT_S))
        if replies or time.monotonic() > end:
            return replies
        time.sleep(0.1)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class LiveServer:
    def __init__(self, settings: ServiceSettings) -> None:
        self.settings = settings
        self.app = create_app(settings)
        self.url = f"http://127.0.0.1:{settings.port}"
        # The service's own server settings (guarded protocol, timeouts, connection bound), as the CLI uses them;
        # with a health port, the probes' own listener too.
        self.probes = ProbeListener(self.app, settings) if settings.health_port is not None else None
        self.server = Server(server_config(self.app, settings, log_level="warning"), probes=self.probes)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def start(self) -> LiveServer:
        self.thread.start()
        deadline = time.monotonic() + 120  # a hang guard: a loaded machine starts slowly
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"the test server on {self.url} did not start")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(120)

    @property
    def runtime(self):
        """The runtime of the one model served (its newest ready version)."""
        return self.app.state.repository.runtime()

    def client(self, **kwargs: Any) -> httpx.Client:
        return loopback_client(base_url=self.url, timeout=120, **kwargs)


@contextmanager
def live_server(model: Path, **overrides: Any) -> Iterator[LiveServer]:
    values: dict[str, Any] = {"no_zenoh": True, "threads": 1, **overrides}
    settings = ServiceSettings(model=model, port=free_port(), **values)
    server = LiveServer(settings).start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def irvs_server(tiny_models: dict[str, Path]) -> Iterator[LiveServer]:
    """The tiny IRvS model served with a 250 ms batching window, so concurrent requests merge however busy the
    machine is (a request alone is served at once, without waiting the window)."""
    with live_server(tiny_models["irvs"], max_batch=64, max_delay_ms=250.0) as server:
        yield server
