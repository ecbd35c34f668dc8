"""HTTP (sync and async), Zenoh (stream and query) and the in-process policy against a real irvs-service."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from clients.errors import PolicyConnectionError, PolicyTimeoutError, ServiceError
from clients.http import AsyncHttpPolicy, HttpConfig, HttpPolicy
from clients.local import LocalPolicy
from clients.zenoh_policy import ZenohPolicy
from tests.clients.conftest import RunningService, free_port

OBS = np.array([[0.0, 0.0], [0.4, -0.3], [-0.8, 0.9]], dtype=np.float32)
SEED = 1234


def test_every_transport_gives_the_same_actions_for_the_same_seed(
    service: RunningService, tiny_models: dict[str, Path]
) -> None:
    with HttpPolicy(service.url) as http:
        reference = http.infer(OBS, seed=SEED, eta_inv=2.0)
        assert reference.actions.shape == (3, 2) and reference.returns.shape == (3,)
        assert reference.model == service.name and reference.timing["sampler_ms"] > 0
        other_seed = http.infer(OBS, seed=SEED + 1, eta_inv=2.0)
    assert not np.array_equal(reference.actions, other_seed.actions)

    async def via_async() -> np.ndarray:
        async with AsyncHttpPolicy(service.url) as policy:
            return (await policy.infer(OBS, seed=SEED, eta_inv=2.0)).actions

    answers = {"async http": asyncio.run(via_async())}
    for mode in ("stream", "query"):
        with ZenohPolicy(service.name, connect=service.zenoh, mode=mode) as zenoh:
            result = zenoh.infer(OBS, seed=SEED, eta_inv=2.0)
            answers[f"zenoh {mode}"] = result.actions
            np.testing.assert_array_equal(result.returns, reference.returns)
    answers["local"] = LocalPolicy(tiny_models["irvs"]).infer(OBS, seed=SEED, eta_inv=2.0).actions
    for name, actions in answers.items():
        np.testing.assert_array_equal(actions, reference.actions, err_msg=name)


def test_async_calls_in_flight_together_are_merged(service: RunningService) -> None:
    async def burst() -> list:
        async with AsyncHttpPolicy(service.url) as policy:
            return await asyncio.gather(*(policy.infer(OBS[:1], seed=i) for i in range(32)))

    results = asyncio.run(burst())
    assert len(results) == 32 and all(r.actions.shape == (1, 2) for r in results)
    assert max(r.timing["batch_rows"] for r in results) > 1


@pytest.mark.parametrize("transport", ["http", "zenoh-stream", "zenoh-query"])
def test_a_refused_request_raises_the_service_message_and_serving_goes_on(
    service: RunningService, transport: str
) -> None:
    if transport == "http":
        policy = HttpPolicy(service.url)
    else:
        policy = ZenohPolicy(service.name, connect=service.zenoh, mode=transport.split("-")[1])
    with policy:
        with pytest.raises(ServiceError, match="obs_dim 2") as caught:
            policy.infer([[0.0, 0.0, 0.0]])
        assert caught.value.status == 422
        with pytest.raises(ValueError, match="num_samples"):
            policy.infer(OBS, num_samples=10**6)  # the client's own check, before anything is sent
        assert policy.infer(OBS, seed=1).actions.shape == (3, 2)


def test_a_late_stream_answer_is_dropped_not_taken_for_the_next(service: RunningService) -> None:
    slow = {"steps": 1000, "num_samples": 1024}
    # Generous limits: on a busy machine the slow call may take a long time, and that is what is measured.
    with HttpPolicy(service.url, timeout=300.0, deadline=300.0) as http:
        expected = http.infer(OBS, seed=SEED).actions
        # How long the slow request takes here and now: the client's timeout is a twentieth of that (a loaded
        # machine may run the next one several times faster or slower).
        slow_s = http.infer(OBS, seed=7, **slow).timing["sampler_ms"] / 1000.0
    with ZenohPolicy(service.name, connect=service.zenoh, mode="stream", timeout=300.0) as policy:
        policy.card()  # matched on the network before the timed request
        policy.config = dataclasses.replace(policy.config, timeout=slow_s / 20)
        with pytest.raises(PolicyTimeoutError):
            policy.infer(OBS, seed=7, **slow)
        # The slow answer arrives on this client's key while the next request waits: skipped by its id.
        # Room to wait behind the slow call still running in the service (long on a busy machine).
        policy.config = dataclasses.replace(policy.config, timeout=300.0, deadline=300.0)
        np.testing.assert_array_equal(policy.infer(OBS, seed=SEED).actions, expected)


def test_unreachable_services_fail_within_the_deadline(service: RunningService) -> None:
    """A 0.5 s deadline is the one honoured, not the default 30 s one (and neither call hangs)."""
    http = HttpPolicy(f"http://127.0.0.1:{free_port()}", deadline=0.5)
    zenoh_policy = ZenohPolicy("nobody", connect=service.zenoh, deadline=0.5)
    default = HttpConfig("http://x").deadline
    for policy, match in ((http, "is irvs-service running"), (zenoh_policy, "--name")):
        start = time.monotonic()
        with policy, pytest.raises(PolicyConnectionError, match=match):
            policy.infer(OBS)
        assert time.monotonic() - start < default / 2


def test_the_async_client_retries_a_refused_connection_under_the_same_deadline():
    """The async face runs the same call as the sync one: refused connections are retried until the deadline,
    then one typed error, for /act and for the card."""

    async def calls() -> None:
        async with AsyncHttpPolicy(f"http://127.0.0.1:{free_port()}", deadline=0.5) as policy:
            start = time.monotonic()
            with pytest.raises(PolicyConnectionError, match="is irvs-service running"):
                await policy.infer(OBS)
            assert time.monotonic() - start < HttpConfig("http://x").deadline / 2
            with pytest.raises(PolicyConnectionError, match="is irvs-service running"):
                await policy.card()

    asyncio.run(calls())


class _DroppingProxy:
    """A loopback TCP proxy to the service that closes its first `drops` connections as soon as a request arrives
    on them (a kept-alive connection the server closed as the request went out), and forwards the rest."""

    def __init__(self, target_port: int, drops: int) -> None:
        self.drops = drops
        self.target_port = target_port
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            if self.drops > 0:
                self.drops -= 1
                conn.recv(65536)
                conn.close()
                continue
            upstream = socket.create_connection(("127.0.0.1", self.target_port))
            for a, b in ((conn, upstream), (upstream, conn)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(source, sink) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        finally:
            for sock in (source, sink):
                with contextlib.suppress(OSError):
                    sock.close()

    def close(self) -> None:
        self.listener.close()


def test_a_connection_dropped_with_no_answer_is_retried_once_then_a_typed_error(
    service: RunningService,
) -> None:
    port = int(service.url.rsplit(":", 1)[1])
    once = _DroppingProxy(port, drops=1)
    try:
        with HttpPolicy(service.url) as direct:
            want = direct.infer(OBS, seed=SEED).actions
        with HttpPolicy(f"http://127.0.0.1:{once.port}") as policy:
            np.testing.assert_array_equal(policy.infer(OBS, seed=SEED).actions, want)
    finally:
        once.close()
    always = _DroppingProxy(port, drops=10)
    try:
        policy = HttpPolicy(f"http://127.0.0.1:{always.port}")
        with policy, pytest.raises(PolicyConnectionError, match="dropped with no answer, 2 times"):
            policy.infer(OBS)
    finally:
        always.close()
