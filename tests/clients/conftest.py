"""A real irvs-service (its CLI in a subprocess: uvicorn on a free loopback port, Zenoh listening on another)
serving the tiny IRvS model, for the client tests."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from tests.loopback import loopback_client

# Limits that only guard against a hang (a loaded machine starts and drains slowly).
START_TIMEOUT_S = 180.0
STOP_TIMEOUT_S = 180.0


@dataclass
class RunningService:
    url: str
    zenoh: str
    name: str
    process: subprocess.Popen
    log: Path


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextlib.contextmanager
def start_service(
    model: Path,
    log_dir: Path,
    *extra: str,
    name: str = "tiny",
    port: int | None = None,
    zport: int | None = None,
) -> Iterator[RunningService]:
    """Start `irvs-service` on loopback (on `port` and Zenoh `zport`, default free ones), wait for /readyz, and stop
    it with SIGTERM afterwards (it must exit 0)."""
    port, zport = port or free_port(), zport or free_port()
    log = log_dir / f"service-{port}.log"
    cmd = [
        sys.executable,
        "-m",
        "service.cli",
        "--model",
        str(model),
        "--name",
        name,
        "--port",
        str(port),
        "--zenoh-listen",
        f"tcp/127.0.0.1:{zport}",
        "--threads",
        "1",
        "--log-level",
        "warning",
        *extra,
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with log.open("w") as out:
        process = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
    url = f"http://127.0.0.1:{port}"
    end = time.monotonic() + START_TIMEOUT_S
    poll = loopback_client(timeout=1.0)  # one for the whole wait
    try:
        while True:
            if process.poll() is not None:
                raise RuntimeError(f"irvs-service exited with {process.returncode}:\n{log.read_text()}")
            with contextlib.suppress(httpx.TransportError):
                if poll.get(f"{url}/readyz").status_code == 200:
                    break
            if time.monotonic() > end:
                raise RuntimeError(
                    f"irvs-service was not ready within {START_TIMEOUT_S} s:\n{log.read_text()}"
                )
            time.sleep(0.1)
        poll.close()
        yield RunningService(url, f"tcp/127.0.0.1:{zport}", name, process, log)
    finally:
        poll.close()
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
    assert process.returncode == 0, f"irvs-service exited with {process.returncode}:\n{log.read_text()}"


@pytest.fixture(scope="session")
def service(
    tiny_models: dict[str, Path], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[RunningService]:
    """The tiny IRvS model behind HTTP and Zenoh, default batching."""
    with start_service(tiny_models["irvs"], tmp_path_factory.mktemp("service")) as running:
        yield running


# The busy service's key, and a request that keeps its one sampler slot busy for about half a second.
API_KEY = "test-key"
SLOW = {"steps": 1000, "num_samples": 2048}


@pytest.fixture(scope="session")
def busy_service(
    tiny_models: dict[str, Path], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[RunningService]:
    """The same model with a one-request queue, one row per batch and an API key (HTTP only)."""
    with start_service(
        tiny_models["irvs"],
        tmp_path_factory.mktemp("busy_service"),
        "--queue-limit",
        "1",
        "--max-batch",
        "1",
        "--api-key",
        API_KEY,
        "--no-zenoh",
    ) as running:
        yield running
