"""The health probes on a port of their own (`--health-port`): a second uvicorn server on a thread of its own, with
its own listening socket and event loop, serving the very probe routes of the main app (`service.routes.health`,
on the main app's state).

On the main port a probe waits its turn with everything else: a flood of connections that reconnect as fast as
they are closed fills the accept queue and the event loop's turns, and a probe there took over a second (2,000
slow-body clients on the 2-core machine; `python -m bench.slowloris`). Here nothing but probes arrives (the port
is for the orchestrator, not behind the Service), the connections are few and short (a head in 2 s, at most 64
open, the longest-waiting closed past that), and the thread gets the GIL whenever the main loop waits.
"""

from __future__ import annotations

import logging
import socket
import threading
import time

import uvicorn
from fastapi import FastAPI

from service.listen import listen_tcp
from service.routes import health
from service.server import guarded_protocol
from service.settings import ServiceSettings

logger = logging.getLogger(__name__)

# The probe port's connection hygiene: probes are short and few.
PROBE_HEAD_TIMEOUT_S = 2.0
PROBE_CONNECTIONS = 64


class ProbeListener:
    def __init__(self, app: FastAPI, settings: ServiceSettings, sock: socket.socket | None = None) -> None:
        """`sock`: the port already bound (the CLI binds it before anything starts, so a busy port is one
        line); None: bound on start()."""
        self.settings = settings
        self.sock = sock
        probe_app = FastAPI(docs_url=None, redoc_url=None, openapi_url=None)
        probe_app.include_router(health.router)
        probe_app.state = app.state  # the repository the main app's lifespan built
        guarded = settings.model_copy(
            update={"header_timeout_s": PROBE_HEAD_TIMEOUT_S, "max_connections": PROBE_CONNECTIONS}
        )
        config = uvicorn.Config(
            probe_app,
            lifespan="off",
            log_level=settings.log_level,
            access_log=False,
            loop="asyncio",
            http=guarded_protocol(guarded),
            timeout_keep_alive=2,
            server_header=False,
        )
        self.server = uvicorn.Server(config)
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        assert self.sock is not None
        return self.sock.getsockname()[1]

    def start(self) -> None:
        """Serve the probes from now on (call it once the main app has started: /readyz reads its state)."""
        if self.sock is None:
            self.sock = bind_probe_port(self.settings.host, self.settings.health_port or 0)
        self._thread = threading.Thread(
            target=self.server.run, kwargs={"sockets": [self.sock]}, name="irvs-probes", daemon=True
        )
        self._thread.start()
        deadline = time.monotonic() + 60
        while not self.server.started and self._thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        logger.info("health probes also on %s:%d", self.settings.host, self.port)

    def stop(self) -> None:
        self.server.should_exit = True
        if self._thread is not None:
            self._thread.join(10)


def bind_probe_port(host: str, port: int) -> socket.socket:
    """The probe port's listening socket; OSError in one sentence when it is taken."""
    return listen_tcp(
        host,
        port,
        backlog=128,
        busy="cannot listen for the health probes on {host}:{port} ({reason}); pass another --health-port",
    )
