"""`irvs-service` as a process: a bad model exits before any port opens; SIGTERM drains and exits 0."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

from tests.service.conftest import free_port

ROOT = Path(__file__).resolve().parents[2]


def _start(*args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "service.cli", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
    )


def _listening(port: int) -> bool:
    with socket.socket() as sock:
        return sock.connect_ex(("127.0.0.1", port)) == 0


def test_a_model_that_fails_the_contract_exits_with_one_sentence(tmp_path):
    bad = tmp_path / "notes.onnx"
    bad.write_text("this is not a model")
    port = free_port()
    proc = _start("--model", str(bad), "--port", str(port), "--no-zenoh")
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert "is not an ONNX model file" in err and "Traceback" not in err
    assert not _listening(port)
    # The environment twin works the same way, and a missing model is named.
    proc = _start(env={"IRVS_MODEL": str(tmp_path / "missing.onnx"), "IRVS_NO_ZENOH": "1"})
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "does not exist" in err


def test_sigterm_answers_what_is_queued_and_exits_zero(tiny_models):
    port = free_port()
    zenoh_port = free_port()
    proc = _start(
        "--model", str(tiny_models["irvs"]), "--port", str(port), "--max-batch", "1", "--threads", "1",
        "--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}",
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None and time.monotonic() < deadline, (
                proc.stderr.read() if proc.poll() else ""
            )
            time.sleep(0.1)
        slow = {"observations": [[0.0, 0.0]], "num_samples": 1024, "steps": 200}
        codes: list[int] = []

        def call() -> None:
            codes.append(httpx.post(f"{url}/act", json=slow, timeout=60).status_code)

        threads = [threading.Thread(target=call) for _ in range(5)]
        for t in threads:
            t.start()
        # Wait until the requests are accepted (queued behind the one being sampled), then ask the process to stop.
        deadline = time.monotonic() + 20
        while True:
            text = httpx.get(f"{url}/metrics", timeout=5).text
            depth = float(re.search(r"^irvs_queue_depth ([0-9.]+)$", text, re.MULTILINE).group(1))
            if depth >= 3 or time.monotonic() > deadline:
                break
            time.sleep(0.02)
        assert depth >= 3, "the slow requests never queued up"
        proc.send_signal(signal.SIGTERM)
        for t in threads:
            t.join(60)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert codes == [200] * 5, (codes, err[-2000:])
    assert proc.returncode == 0, err[-2000:]
    assert "drained" in err and not _listening(port) and not _listening(zenoh_port)
