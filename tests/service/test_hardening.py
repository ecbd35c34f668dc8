"""The service under hostile and heavy traffic, against a real uvicorn: the work budget, clients that leave,
slow and silent connections, malformed heads, readiness under load, metrics labels, offline API docs."""

from __future__ import annotations

import contextlib
import json
import math
import re
import socket
import time

import httpx
import pytest

from service.protocol.sampler import SamplerSettings
from tests.prometheus import metric
from tests.service.conftest import live_server

# The small request (64 rows, 4096 chains, 1000 steps) that used to hold a server for half an hour.
HEAVY = {"observations": [[0.0, 0.0]] * 64, "num_samples": 4096, "steps": 1000}
# One request that keeps the tiny model's sampler busy far longer than any probe takes.
LONG = {"observations": [[0.0, 0.0]], "num_samples": 4096, "steps": 1000}


def _recv_all(sock: socket.socket, limit_s: float = 120.0) -> bytes:
    sock.settimeout(limit_s)
    chunks = []
    while True:
        try:
            chunk = sock.recv(65536)
        except (ConnectionResetError, TimeoutError):
            break
        if not chunk:
            break
        chunks.append(chunk)
    return b"".join(chunks)


def _json_body(raw: bytes) -> tuple[int, dict]:
    head, _, body = raw.partition(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    return status, json.loads(body)


def _metric(text: str, name: str, **labels: str) -> float:
    return metric(text, name, **labels)


def _wait_until(predicate, limit_s: float = 180.0, every_s: float = 0.02) -> bool:
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(every_s)
    return predicate()


def test_a_request_over_the_work_budget_is_refused_naming_the_budget(tiny_models):
    with live_server(tiny_models["irvs"], max_work_gflop=1.0) as server, server.client() as client:
        body = json.dumps(HEAVY, separators=(",", ":"))
        assert len(body) < 700  # a few hundred bytes, well inside every size cap
        resp = client.post("/act", content=body, headers={"content-type": "application/json"})
        assert resp.status_code == 422
        message = resp.json()["error"]
        assert "GFLOP" in message and "--max-work-gflop" in message and "64 rows x 4096 chains" in message
        # The model's default request is far inside the budget.
        assert client.post("/act", json={"observations": [[0.0, 0.0]]}).status_code == 200
        text = client.get("/metrics").text
        assert _metric(text, "irvs_rejected_total", reason="work") == 1.0


def test_a_client_that_disconnects_has_its_job_dropped_and_the_next_request_is_served(tiny_models):
    with live_server(tiny_models["irvs"], max_batch=1, max_work_s=3600) as server, server.client() as client:
        body = json.dumps(LONG).encode()
        sock = socket.create_connection(("127.0.0.1", server.settings.port))
        sock.sendall(
            b"POST /act HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n"
            + f"content-length: {len(body)}\r\n\r\n".encode()
            + body
        )
        assert _wait_until(
            lambda: server.runtime.batcher._running is not None or server.runtime.batcher.depth
        )
        sock.close()
        assert _wait_until(
            lambda: _metric(client.get("/metrics").text, "irvs_dropped_total", reason="client_gone") == 1.0
        )
        # The abandoned call stops between steps; the worker serves the next request.
        resp = client.post("/act", json={"observations": [[0.0, 0.0]], "seed": 1})
        assert resp.status_code == 200, resp.text


def test_a_flood_of_slow_connections_evicts_itself_and_healthz_keeps_answering(tiny_models):
    # Far more slow sockets than the bound; a long head timeout, so eviction (not the timer) protects.
    with live_server(tiny_models["irvs"], max_connections=32, header_timeout_s=120.0) as server:
        flood: list[socket.socket] = []
        try:
            for i in range(300):
                sock = socket.create_connection(("127.0.0.1", server.settings.port))
                if i % 2:
                    sock.sendall(b"GET /healthz HTTP/1.1\r\nhost: x\r\n")  # a head that never ends
                flood.append(sock)
            answered = 0
            with server.client() as client:
                for _ in range(20):
                    resp = client.get("/healthz", headers={"connection": "close"})
                    answered += resp.status_code == 200
            assert answered == 20
            assert len(server.server.server_state.connections) <= 32 + 1
            # The evicted slow sockets were closed by the server (EOF, or a 408 for a partial head).
            closed = 0
            for sock in flood[:100]:
                sock.setblocking(False)
                try:
                    data = sock.recv(4096)
                    closed += data == b"" or data.startswith(b"HTTP/1.1 408")
                except BlockingIOError:
                    pass
                except ConnectionResetError:
                    closed += 1
            assert closed > 0
        finally:
            for sock in flood:
                sock.close()


def test_slow_heads_and_bodies_get_a_json_408_and_silent_sockets_are_closed(tiny_models):
    with live_server(tiny_models["irvs"], header_timeout_s=0.3, body_timeout_s=0.3) as server:
        port = server.settings.port
        with socket.create_connection(("127.0.0.1", port)) as sock:
            sock.sendall(b"POST /act HTTP/1.1\r\nhost: x\r\n")
            status, body = _json_body(_recv_all(sock))
            assert status == 408 and "headers did not arrive" in body["error"]
        with socket.create_connection(("127.0.0.1", port)) as sock:
            assert _recv_all(sock) == b""  # silent: closed without a word
        with socket.create_connection(("127.0.0.1", port)) as sock:
            sock.sendall(b'POST /act HTTP/1.1\r\nhost: x\r\ncontent-length: 100\r\n\r\n{"observ')
            status, body = _json_body(_recv_all(sock))
            assert status == 408 and "body did not arrive" in body["error"]
        with socket.create_connection(("127.0.0.1", port)) as sock:
            sock.sendall(b"GARBAGE\x00\r\n\r\n")
            status, body = _json_body(_recv_all(sock))
            assert status == 400 and "not valid HTTP/1.1" in body["error"]
        with httpx.Client(base_url=server.url, timeout=30) as client:
            assert client.get("/healthz").status_code == 200


def test_readyz_says_busy_while_the_estimated_wait_exceeds_the_bound(tiny_models):
    with (
        live_server(
            tiny_models["irvs"], max_batch=1, max_queue_wait_s=0.001, max_work_s=3600, max_queued_work_s=3600
        ) as server,
        server.client() as c,
    ):
        assert c.get("/readyz").status_code == 200
        # Measure the throughput with one call, then queue a long job behind a long job.
        assert (
            c.post("/act", json={"observations": [[0.0, 0.0]], "num_samples": 64, "steps": 50}).status_code
            == 200
        )
        jobs = [
            server.runtime.submit(server.runtime.observations([[0.0, 0.0]]), _overrides(LONG))
            for _ in range(2)
        ]
        try:
            busy = c.get("/readyz")
            assert busy.status_code == 503 and busy.json()["status"].startswith("busy: estimated queue wait")
            assert c.get("/v2/health/ready").status_code == 503
        finally:
            for job in jobs:
                server.runtime.batcher.abandon(job)
        assert _wait_until(lambda: c.get("/readyz").status_code == 200)


def _overrides(body: dict):
    from service.protocol.sampler import SamplerSettings

    return SamplerSettings(num_samples=body["num_samples"], steps=body["steps"])


def test_metrics_label_docs_openapi_and_413_by_route(tiny_models):
    with live_server(tiny_models["irvs"], max_body_bytes=1024) as server, server.client() as client:
        assert client.get("/docs").status_code == 200
        assert client.get("/openapi.json").status_code == 200
        assert client.post("/act", content=b"[" * 2048).status_code == 413
        assert client.get("/no/such/path").status_code == 404
        text = client.get("/metrics").text
        assert _metric(text, "irvs_requests_total", endpoint="/docs", status="200") == 1.0
        assert _metric(text, "irvs_requests_total", endpoint="/openapi.json", status="200") == 1.0
        assert _metric(text, "irvs_requests_total", endpoint="/act", status="413") == 1.0
        assert _metric(text, "irvs_requests_total", endpoint="unmatched", status="404") == 1.0


def test_docs_and_redoc_load_their_assets_from_the_service_and_need_no_key(tiny_models):
    with live_server(tiny_models["bc"], api_key="s3cret") as server, server.client() as client:
        for page, asset in (("/docs", "swagger-ui-bundle.js"), ("/redoc", "redoc.standalone.js")):
            html = client.get(page)
            assert html.status_code == 200, page
            scripts = re.findall(r'(?:src|href)="([^"]+)"', html.text)
            assert scripts and all(s.startswith("/") for s in scripts), scripts  # nothing from another host
            assert f"/docs/assets/{asset}" in scripts
            for url in scripts:
                resp = client.get(url)
                assert resp.status_code == 200 and len(resp.content) > 1000, url
        assert client.get("/docs/assets/nope.js").status_code == 404
        assert client.get("/v1/model").status_code == 401


def test_a_body_that_is_not_utf8_gets_the_same_422_as_malformed_json(irvs_server):
    with irvs_server.client() as client:
        bad = client.post("/act", content=b"\xff\xfe{", headers={"content-type": "application/json"})
        malformed = client.post("/act", content=b"{nope", headers={"content-type": "application/json"})
        assert bad.status_code == malformed.status_code == 422
        assert "not valid JSON" in bad.json()["error"]
        # No Content-Type at all is read as JSON.
        none = client.post("/act", content=json.dumps({"observations": [[0.0, 0.0]]}).encode())
        assert none.status_code == 200, none.text


@pytest.mark.parametrize("kind", ["dir", "missing"])
def test_a_directory_or_a_missing_file_as_model_says_which(tmp_path, kind):
    from service.model import ModelContractError, load_model

    path = tmp_path if kind == "dir" else tmp_path / "missing.onnx"
    with pytest.raises(ModelContractError, match="is a directory" if kind == "dir" else "does not exist"):
        load_model(path)


def test_observations_near_float32s_limit_get_finite_numbers_never_null(irvs_server):
    # Held at OBS_STD_LIMIT standard deviations from the data's mean, they no longer overflow the network.
    with irvs_server.client() as client:
        resp = client.post("/act", json={"observations": [[3.4e38, -3.4e38]], "seed": 0})
    assert resp.status_code == 200, resp.text
    body = resp.json()
    values = [*body["energies"], *body["returns"], *body["actions"][0]]
    assert all(isinstance(v, float) and math.isfinite(v) for v in values), body


def test_a_head_over_the_bound_gets_a_json_400_whole_or_in_pieces_and_the_server_goes_on(irvs_server):
    port = irvs_server.settings.port
    limit = irvs_server.settings.max_header_bytes
    big = b"x-pad: " + b"a" * (limit + 100) + b"\r\n"
    body = b'{"observations": [[0.1, 0.2]]}'
    complete = (
        b"POST /act HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n" + big
        + b"content-length: " + str(len(body)).encode() + b"\r\n\r\n" + body
    )  # fmt: skip
    # The whole request in one send (the head completes, its body in the same read) ...
    with socket.create_connection(("127.0.0.1", port)) as sock:
        sock.sendall(complete)
        status, answer = _json_body(_recv_all(sock))
        assert status == 400 and f"head over {limit} bytes" in answer["error"]
    # ... and a head that never completes, sent in pieces past the bound.
    with socket.create_connection(("127.0.0.1", port)) as sock:
        sock.sendall(b"POST /act HTTP/1.1\r\nhost: x\r\n")
        try:
            for _ in range(4):
                sock.sendall(b"x-pad: " + b"b" * (limit // 3) + b"\r\n")
                time.sleep(0.05)  # separate reads, so no one read holds the whole head
        except (BrokenPipeError, ConnectionResetError):
            pass  # closed once past the bound: the answer is already waiting to be read
        status, answer = _json_body(_recv_all(sock))
        assert status == 400 and f"head over {limit} bytes" in answer["error"]
    # A head well under the bound is served.
    with httpx.Client(base_url=irvs_server.url, timeout=30) as client:
        headers = {"content-type": "application/json", "x-pad": "c" * (limit // 2)}
        resp = client.post("/act", content=body, headers=headers)
        assert resp.status_code == 200, resp.text


@pytest.mark.parametrize(
    "shape",
    [[4294967296, 4294967296], [2**62, 4], [2**64 + 1, 2], [10**30, 2], [0, 2], [1, 2**32 + 2]],
)
def test_a_kserve_shape_whose_element_count_overflows_gets_a_422_not_a_500(irvs_server, shape):
    name = irvs_server.settings.served_name
    request = {"inputs": [{"name": "obs", "shape": shape, "datatype": "FP32", "data": []}]}
    with irvs_server.client() as client:
        resp = client.post(f"/v2/models/{name}/infer", json=request)
        assert resp.status_code == 422, resp.text
        assert "input 'obs'" in resp.json()["error"] and "Traceback" not in resp.text
        assert len(resp.content) < 600
        good = {"inputs": [{"name": "obs", "shape": [1, 2], "datatype": "FP32", "data": [0.0, 0.0]}]}
        assert client.post(f"/v2/models/{name}/infer", json=good).status_code == 200


def test_a_client_that_leaves_mid_body_is_counted_499_never_500(irvs_server):
    port = irvs_server.settings.port
    for _ in range(3):
        with socket.create_connection(("127.0.0.1", port)) as sock:
            sock.sendall(
                b"POST /act HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n"
                b'content-length: 100000\r\n\r\n{"observations": [[0.1'
            )
            time.sleep(0.2)  # the head is read and the body has begun before the client goes

    def counted() -> float:
        with irvs_server.client() as client:
            return _metric(client.get("/metrics").text, "irvs_requests_total", endpoint="/act", status="499")

    assert _wait_until(lambda: counted() >= 3.0)
    with irvs_server.client() as client:
        text = client.get("/metrics").text
    assert 'status="500"' not in text, [line for line in text.splitlines() if 'status="500"' in line]


@pytest.mark.parametrize("count", [3000, 4000])
def test_deep_pipelining_is_served_without_a_false_head_too_large(irvs_server, count):
    request = b"GET /healthz HTTP/1.1\r\nhost: x\r\n\r\n"
    with socket.create_connection(("127.0.0.1", irvs_server.settings.port)) as sock:
        sock.sendall(request * count + b"GET /healthz HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n")
        raw = _recv_all(sock)
    assert raw.count(b"HTTP/1.1 200 ") == count + 1 and b" 400 " not in raw, raw[:300]


def _slow_body(port: int) -> socket.socket:
    """A connection that sent a head promising 100 kB of body, and one byte of it."""
    sock = socket.create_connection(("127.0.0.1", port))
    sock.sendall(
        b"POST /act HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ncontent-length: 100000\r\n\r\n{"
    )
    return sock


def test_connections_still_sending_their_body_are_evicted_for_probes(tiny_models):
    # Far more slow bodies than the bound, no rate bound and long timeouts: eviction alone keeps probes in.
    with live_server(
        tiny_models["irvs"], max_connections=32, body_timeout_s=300.0, min_body_rate=0
    ) as server:
        port = server.settings.port
        flood = [_slow_body(port) for _ in range(100)]
        try:
            with server.client() as client:
                for path in ("/healthz", "/readyz") * 10:
                    resp = client.get(path, headers={"connection": "close"})
                    assert resp.status_code == 200, (path, resp.text)
            assert len(server.server.server_state.connections) <= 32 + 1
            answers = []
            for sock in flood[:60]:
                sock.setblocking(False)
                with contextlib.suppress(BlockingIOError, ConnectionResetError):
                    answers.append(sock.recv(4096))
            evicted = [a for a in answers if a.startswith(b"HTTP/1.1 408")]
            assert evicted and all(b"closed the one that had waited longest" in a for a in evicted)
        finally:
            for sock in flood:
                sock.close()
        with server.client() as client:
            text = client.get("/metrics").text
        assert _metric(text, "irvs_requests_total", endpoint="/act", status="408") >= len(evicted)
        assert 'status="500"' not in text


def test_a_body_slower_than_the_minimum_rate_gets_408(tiny_models):
    with live_server(tiny_models["irvs"], min_body_rate=1024.0) as server:
        with _slow_body(server.settings.port) as sock:
            sock.settimeout(120)
            start = time.monotonic()
            data = b""
            try:
                while not data:
                    sock.sendall(b" ")  # a byte a second: far under 1 kB/s
                    try:
                        sock.settimeout(1.0)
                        data = sock.recv(4096)
                    except TimeoutError:
                        pass
                    assert time.monotonic() - start < 120
            except (BrokenPipeError, ConnectionResetError):
                data = _recv_all(sock)
            status, body = _json_body(data + _recv_all(sock))
            assert (
                status == 408
                and "under the 1024 bytes/s" in body["error"]
                and "--min-body-rate" in body["error"]
            )
        with server.client() as client:
            # A body sent at once is served as ever.
            assert client.post("/act", json={"observations": [[0.0, 0.0]]}).status_code == 200
            text = client.get("/metrics").text
        assert _metric(text, "irvs_requests_total", endpoint="/act", status="408") == 1.0


def test_when_every_connection_is_busy_the_reserve_still_takes_probes(tiny_models):
    with live_server(
        tiny_models["irvs"], max_connections=8, max_batch=1, max_work_s=3600, max_queued_work_s=3600
    ) as server:
        port = server.settings.port
        body = json.dumps(LONG).encode()
        busy = []
        try:
            for _ in range(8):
                sock = socket.create_connection(("127.0.0.1", port))
                sock.sendall(
                    b"POST /act HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\n"
                    + f"content-length: {len(body)}\r\n\r\n".encode()
                    + body
                )
                busy.append(sock)
            # All eight sent in full and wait for the sampler: none may be evicted.
            assert _wait_until(lambda: server.runtime.batcher.depth + 1 >= 8)
            for path in ("/healthz", "/readyz", "/v2/health/live"):
                with socket.create_connection(("127.0.0.1", port)) as probe:
                    probe.sendall(f"GET {path} HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n".encode())
                    raw = _recv_all(probe)
                    assert raw.startswith(b"HTTP/1.1 200") or path == "/readyz", raw[:200]
                    assert b" 503 " not in raw.split(b"\r\n")[0] or path == "/readyz"  # readyz may say busy
            with socket.create_connection(("127.0.0.1", port)) as other:
                other.sendall(b"GET /v1/model HTTP/1.1\r\nhost: x\r\n\r\n")
                status, answer = _json_body(_recv_all(other))
                assert status == 503 and "health probes only" in answer["error"]
        finally:
            for sock in busy:
                sock.close()


def test_a_flood_leaves_a_few_log_lines_not_one_per_connection(tiny_models, caplog):
    with (
        caplog.at_level("INFO"),
        live_server(tiny_models["irvs"], max_connections=16, min_body_rate=0) as server,
    ):
        port = server.settings.port
        for _ in range(100):
            with socket.create_connection(("127.0.0.1", port)) as sock:
                sock.sendall(b"GARBAGE\x00\r\n\r\n")
                _recv_all(sock)
        flood = [_slow_body(port) for _ in range(100)]  # evictions, one after another
        for sock in flood:
            sock.close()
        with server.client() as client:
            assert client.get("/healthz").status_code == 200
    lines = [r for r in caplog.records if r.name.startswith(("service", "uvicorn")) and r.levelno >= 30]
    # Each kind at most once per 10 s, process-wide (an earlier test may have used this interval's line).
    assert len(lines) <= 10, [r.getMessage() for r in lines]


def test_a_fresh_service_estimates_a_large_request_near_what_it_takes(tiny_models):
    # One row at the defaults was all a fresh service had measured: its rate priced a large block far too high.
    with live_server(tiny_models["irvs"], max_batch=64) as server:
        runtime = server.runtime
        spec = SamplerSettings(num_samples=512, steps=100)
        job = runtime.submit(runtime.observations([[0.0, 0.0]] * 64), spec)
        assert _wait_until(lambda: job.running or job.future.done(), every_s=0.001)
        estimate = runtime.batcher.estimated_wait_s()
        took = job.future.result(timeout=600).sampler_s
    assert 0.2 < estimate / took < 5.0, (estimate, took)


def test_a_request_over_the_seconds_budget_is_refused_naming_it(tiny_models):
    with live_server(tiny_models["irvs"], max_work_s=2.0) as server, server.client() as client:
        resp = client.post("/act", json=HEAVY)
        assert resp.status_code == 422
        message = resp.json()["error"]
        assert "--max-work-s" in message and "s of sampling on this service" in message, message
        assert client.post("/act", json={"observations": [[0.0, 0.0]]}).status_code == 200


def test_the_queue_admits_work_up_to_its_cap_and_a_lone_request_always(tiny_models):
    with (
        live_server(tiny_models["irvs"], max_batch=1, max_work_s=3600, max_queued_work_s=1e-3) as server,
        server.client() as client,
    ):
        runtime = server.runtime
        running = runtime.submit(runtime.observations([[0.0, 0.0]]), _overrides(LONG))
        assert _wait_until(lambda: running.running or running.future.done(), every_s=0.001)
        waiting = runtime.submit(runtime.observations([[0.0, 0.0]]), _overrides(LONG))  # alone in the queue
        try:
            resp = client.post("/act", json={"observations": [[0.0, 0.0]], "num_samples": 64, "steps": 50})
            assert resp.status_code == 503 and resp.headers["retry-after"] == "1"
            assert "the queue holds" in resp.json()["error"] and "--max-queued-work-s" in resp.json()["error"]
            assert _metric(client.get("/metrics").text, "irvs_rejected_total", reason="queued_work") == 1.0
        finally:
            for job in (running, waiting):
                runtime.batcher.abandon(job)
        assert _wait_until(
            lambda: client.post("/act", json={"observations": [[0.0, 0.0]]}).status_code == 200
        )


def test_the_health_port_answers_the_probes_alone_and_follows_readiness(tiny_models):
    from tests.service.conftest import free_port

    probe_port = free_port()
    with live_server(tiny_models["irvs"], health_port=probe_port) as server:
        url = f"http://127.0.0.1:{probe_port}"
        # A connection per probe, as the kubelet's: a kept-alive one idle past the port's 2 s keep-alive (the
        # slow head below takes that long) races the server closing it and reads a reset.
        no_keep_alive = httpx.Limits(max_keepalive_connections=0)
        with httpx.Client(base_url=url, timeout=30, limits=no_keep_alive) as probes:
            assert probes.get("/healthz").json() == {"status": "alive"}
            assert (
                probes.get("/readyz").status_code == 200 and probes.get("/v2/health/ready").status_code == 200
            )
            assert probes.get("/v2/health/live").json() == {"live": True}
            # Nothing else is served there.
            assert probes.post("/act", json={"observations": [[0.0, 0.0]]}).status_code in (404, 405)
            assert probes.get("/metrics").status_code == 404
            # A slow head there is closed quickly (2 s), and probes go on meanwhile.
            with socket.create_connection(("127.0.0.1", probe_port)) as slow:
                slow.sendall(b"GET /healthz HTTP/1.1\r\nhost: x\r\n")
                assert probes.get("/healthz").status_code == 200
                status, _ = _json_body(_recv_all(slow, 60))
                assert status == 408
            server.runtime.begin_drain()  # readiness follows the service: 503 once it drains
            assert probes.get("/readyz").status_code == 503
