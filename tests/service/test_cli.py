"""`irvs-service` as a process: a bad model exits before any port opens; SIGTERM drains and exits 0."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx

from tests.loopback import loopback_client
from tests.prometheus import has_metric, metric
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
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 2
    assert "is not an ONNX model file" in err and "Traceback" not in err
    assert not _listening(port)
    # The environment twin works the same way, and a missing model is named.
    proc = _start(env={"IRVS_MODEL": str(tmp_path / "missing.onnx"), "IRVS_NO_ZENOH": "1"})
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 2 and "does not exist" in err


def _wait_ready(proc: subprocess.Popen, url: str, limit_s: float = 180.0) -> None:
    deadline = time.monotonic() + limit_s
    with loopback_client() as poll:
        while True:
            try:
                if poll.get(f"{url}/readyz", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            assert proc.poll() is None and time.monotonic() < deadline, (
                proc.stderr.read() if proc.poll() else ""
            )
            time.sleep(0.1)


def _queue_depth(client: httpx.Client, url: str) -> float:
    text = client.get(f"{url}/metrics").text
    assert has_metric(text, "irvs_queue_depth"), "irvs_queue_depth not in /metrics"
    return metric(text, "irvs_queue_depth")


REFUSED = -1  # a connection refused after SIGTERM (the request was never accepted)


def _post_or_refused(url: str, body: dict) -> tuple[int, dict]:
    """POST /act once: (status, answer), or (REFUSED, {}) when the request never reached the service: refused at
    connect once the service stopped listening, reset while still in the listen backlog when the listener
    closed, or closed unread with its connection; none of these had a job in the service."""
    try:
        with loopback_client() as client:
            resp = client.post(f"{url}/act", json=body, timeout=600)
    except (httpx.ConnectError, httpx.ReadError, httpx.RemoteProtocolError):
        return REFUSED, {}
    return resp.status_code, resp.json()


def test_sigterm_answers_what_is_queued_and_exits_zero(tiny_models):
    port = free_port()
    zenoh_port = free_port()
    # A drain deadline far past what five requests take on any machine: it only guards against a hang.
    proc = _start(
        "--model", str(tiny_models["irvs"]), "--port", str(port), "--max-batch", "1", "--threads", "1",
        "--zenoh-listen", f"tcp/127.0.0.1:{zenoh_port}", "--drain-timeout-s", "300",
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        _wait_ready(proc, url)
        slow = {"observations": [[0.0, 0.0]], "num_samples": 2048, "steps": 300}
        codes: list[int] = []

        def call() -> None:
            codes.append(_post_or_refused(url, slow)[0])

        threads = [threading.Thread(target=call) for _ in range(5)]
        for t in threads:
            t.start()
        # Wait until some requests are accepted and still waiting (queued behind the one being sampled), then
        # ask the process to stop. How many got in first is the machine's doing: the test counts them.
        deadline = time.monotonic() + 120
        with loopback_client() as poll:
            while True:
                depth = _queue_depth(poll, url)
                if depth >= 2 or time.monotonic() > deadline:
                    break
                time.sleep(0.02)
        # Two waiting: the worker has taken (or answered) another one, or is about to take one of these.
        assert depth >= 2, "the slow requests never queued up"
        proc.send_signal(signal.SIGTERM)
        for t in threads:
            t.join(600)
        out, err = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
    # Everything accepted before the signal is served (a request that arrives after it rightly gets 503, and is
    # told the service is shutting down, or finds it no longer listening): at least the two seen waiting.
    assert len(codes) == 5 and codes.count(200) >= 2 and set(codes) <= {200, 503, REFUSED}, (
        codes,
        err[-2000:],
    )
    assert proc.returncode == 0, err[-2000:]
    assert "every accepted request was served" in err and not _listening(port) and not _listening(zenoh_port)


def test_sigterm_with_64_heavy_requests_in_flight_answers_each_200_or_503_and_counts_what_it_dropped(
    tiny_models,
):
    port = free_port()
    proc = _start(
        "--model", str(tiny_models["irvs"]), "--port", str(port), "--no-zenoh", "--max-batch", "1",
        "--threads", "1", "--drain-timeout-s", "1", "--max-queued-work-s", "3600",  # all 64 queue up
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    heavy = {"observations": [[0.0, 0.0]], "num_samples": 2048, "steps": 500}
    codes: list[int] = []
    bodies: list[dict] = []
    lock = threading.Lock()
    try:
        _wait_ready(proc, url)

        def call(i: int) -> None:
            # A request still on its way when the service stopped listening is refused (counted below).
            code, answer = _post_or_refused(url, {**heavy, "seed": i})
            with lock:
                codes.append(code)
                bodies.append(answer)

        threads = [threading.Thread(target=call, args=(i,)) for i in range(64)]
        for t in threads:
            t.start()
        # Most of them accepted (queued or already answered) before the signal; a request still on its way gets
        # the refusal of a service that is shutting down, which the counts below tell apart from a drop.
        deadline = time.monotonic() + 120
        with loopback_client() as poll:
            while True:
                depth = _queue_depth(poll, url)
                with lock:
                    accepted = depth + len(codes)
                if accepted >= 48 or time.monotonic() > deadline:
                    break
                time.sleep(0.02)
        assert accepted >= 48, "the heavy requests never queued up"
        proc.send_signal(signal.SIGTERM)
        for t in threads:
            t.join(300)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert len(codes) == 64 and set(codes) <= {200, 503, REFUSED}, (sorted(set(codes)), err[-2000:])
    # Only requests the service had not accepted before the signal may find the port closed.
    assert codes.count(REFUSED) <= 64 - accepted, (codes.count(REFUSED), accepted)
    assert "Traceback" not in err
    refusals = [b["error"] for b, c in zip(bodies, codes, strict=True) if c == 503]
    assert all("shutting down" in e for e in refusals), refusals
    # Accepted and answered 503 at the drain deadline: its own message (a late arrival is only refused).
    dropped = sum("could not serve this request in time" in e for e in refusals)
    if dropped:
        # The exit code says work was dropped, and the count is the true one.
        assert proc.returncode == 3, err[-2000:]
        assert f"{dropped} accepted requests were answered 503 at the drain deadline" in err
    else:
        assert proc.returncode == 0 and "every accepted request was served" in err


def test_exit_codes_inspect_anywhere_zenoh_switch_and_busy_ports(tiny_models, tmp_path):
    model = str(tiny_models["irvs"])
    # No model and a missing model are the same kind of mistake: exit 2, one sentence each.
    env = {k: v for k, v in os.environ.items() if k != "IRVS_MODEL"}
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", "--no-zenoh"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 2 and "a model is required" in proc.stderr and "Traceback" not in proc.stderr
    proc = _start("--model", str(tmp_path), "--no-zenoh")
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 2 and "is a directory" in err
    # inspect as a later argument, with --model, and into a pipe that closes early.
    for args in (["--model", model, "inspect"], ["inspect", "--model", model], ["inspect", model]):
        proc = _start(*args)
        out, err = proc.communicate(timeout=300)
        assert proc.returncode == 0 and "algorithm  irvs" in out, (args, err)
    shell = subprocess.run(
        f"{sys.executable} -m service.cli inspect {model} | head -n 1", shell=True, cwd=ROOT, capture_output=True,
        text=True, timeout=300,
    )  # fmt: skip
    assert (
        shell.stdout.startswith("model ")
        and "BrokenPipeError" not in shell.stderr
        and "Traceback" not in shell.stderr
    )
    # A busy HTTP port, and a busy Zenoh port (with IRVS_NO_ZENOH=1 switched back on by --zenoh): one line, exit 1.
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        busy = taken.getsockname()[1]
        proc = _start("--model", model, "--port", str(busy), "--no-zenoh")
        _, err = proc.communicate(timeout=300)
        assert (
            proc.returncode == 1 and "cannot listen for HTTP" in err and len(err.strip().splitlines()) <= 2
        ), err
        proc = _start(
            "--model", model, "--port", str(free_port()), "--zenoh", "--zenoh-listen", f"tcp/127.0.0.1:{busy}",
            env={"IRVS_NO_ZENOH": "1"},
        )  # fmt: skip
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 1 and "cannot listen for Zenoh" in err and "Traceback" not in err, err


def test_the_listening_socket_gives_connections_with_nagle_off():
    """The CLI binds its own socket (a busy port is one line); asyncio turns Nagle off only on connections whose
    socket names IPPROTO_TCP, and with Nagle on a keep-alive answer's body waits for the client's delayed ACK."""
    from service.cli import _bind

    sock = _bind("127.0.0.1", 0)
    seen: list[int] = []

    class Probe(asyncio.Protocol):
        def connection_made(self, transport: asyncio.BaseTransport) -> None:
            accepted = transport.get_extra_info("socket")
            seen.append(accepted.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))
            transport.close()

    async def connect_once() -> None:
        server = await asyncio.get_running_loop().create_server(Probe, sock=sock)  # as uvicorn serves it
        reader, writer = await asyncio.open_connection(*sock.getsockname()[:2])
        await reader.read()  # until the server side closes
        writer.close()
        server.close()
        await server.wait_closed()

    asyncio.run(asyncio.wait_for(connect_once(), 300))  # a hang guard
    assert len(seen) == 1 and seen[0] != 0
