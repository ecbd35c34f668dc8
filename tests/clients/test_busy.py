"""Retry-After, deadlines and the API key, against a service whose queue holds one request."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from clients.errors import PolicyTimeoutError, ServiceBusyError, ServiceError
from clients.http import AsyncHttpPolicy, HttpPolicy
from tests.clients.conftest import API_KEY, RunningService
from tests.loopback import loopback_client
from tests.prometheus import metric

OBS = np.zeros((1, 2), dtype=np.float32)


def test_the_api_key_is_sent_and_a_missing_one_is_a_typed_error(busy_service: RunningService) -> None:
    with HttpPolicy(busy_service.url) as anonymous, pytest.raises(ServiceError) as caught:
        anonymous.infer(OBS)
    assert caught.value.status == 401
    with HttpPolicy(busy_service.url, api_key=API_KEY) as policy:
        assert policy.infer(OBS, seed=0).actions.shape == (1, 2)
        assert policy.card()["obs_dim"] == 2


# A request that holds the one sampler slot far longer than a probe takes.
HOLD = {"steps": 1000, "num_samples": 2048}
HEADERS = {"Authorization": f"Bearer {API_KEY}"}
# Hang guards: on a loaded machine one held request can take minutes.
LIMIT_S = 600.0


def _refused(service: RunningService) -> float:
    """503s for a full queue so far (a counter: the tests below read it before and after a call)."""
    with loopback_client(headers=HEADERS, timeout=LIMIT_S) as client:
        text = client.get(f"{service.url}/metrics").text
    return metric(text, "irvs_rejected_total", reason="queue_full")


def _hold(service: RunningService, seed: int) -> threading.Thread:
    body = {"observations": OBS.tolist(), "seed": seed, **HOLD}

    def send() -> None:
        with loopback_client(headers=HEADERS, timeout=LIMIT_S) as client:
            client.post(f"{service.url}/act", json=body)

    thread = threading.Thread(target=send)
    thread.start()
    return thread


def _fill_queue(service: RunningService) -> list[threading.Thread]:
    """Two held requests, one in the sampler and one waiting: the queue (limit 1) is full until the first one is
    answered. Each is sent once (no retries), and the probes carry a 1 ms deadline, so a probe is refused (503
    when full, 429 while a held request runs) and never takes the waiting slot: once a probe sees 503, both held
    requests are in, and the only 503s from then on are the ones a test asks for."""
    end = time.monotonic() + LIMIT_S
    probe = {"observations": OBS.tolist(), "deadline_ms": 1}
    with loopback_client(headers=HEADERS, timeout=LIMIT_S) as prober:
        while time.monotonic() < end:
            threads = [_hold(service, 0)]
            time.sleep(0.1)
            threads.append(_hold(service, 1))
            while any(t.is_alive() for t in threads):
                resp = prober.post(f"{service.url}/act", json=probe)
                if resp.status_code == 503:
                    assert resp.headers["retry-after"] == "1"
                    return threads
                time.sleep(0.02)
            # Both held requests were answered before a probe found the queue full (one arrived while a probe
            # was being served, or they ran one after the other): hold it again.
    raise AssertionError("the queue never filled")


def _join(threads: list[threading.Thread]) -> None:
    for thread in threads:
        thread.join(timeout=LIMIT_S)


# A full queue lasts as long as the request in the sampler: on a loaded machine it may end before a check has
# made its call. A check whose call was served (the queue had room again), or not answered within its 0.9 s (the
# machine was slower than that), says nothing: it is made again on a freshly filled queue, a few times at most.
ATTEMPTS = 5


@pytest.mark.timeout(3600)  # a hang guard: each try holds the sampler twice, minutes on a loaded machine
def test_a_full_queue_raises_busy_at_a_short_deadline(busy_service: RunningService) -> None:
    # Retry-After (1 s) is past the 0.9 s deadline: give up after the first try instead of sleeping through it.
    for _ in range(ATTEMPTS):
        threads = _fill_queue(busy_service)
        try:
            with HttpPolicy(busy_service.url, api_key=API_KEY, deadline=0.9) as hurried:
                hurried.infer(OBS)
        except ServiceBusyError as caught:
            assert caught.retry_after == 1.0 and "after 1 tries" in str(caught)
            break
        except PolicyTimeoutError:
            pass
        finally:
            _join(threads)
    else:
        raise AssertionError(f"never busy in {ATTEMPTS} tries")

    async def hurried_async() -> None:
        async with AsyncHttpPolicy(busy_service.url, api_key=API_KEY, deadline=0.9) as policy:
            await policy.infer(OBS)

    for _ in range(ATTEMPTS):
        threads = _fill_queue(busy_service)
        try:
            asyncio.run(hurried_async())
        except ServiceBusyError as caught:
            assert caught.retry_after == 1.0
            break
        except PolicyTimeoutError:
            pass
        finally:
            _join(threads)
    else:
        raise AssertionError(f"never busy in {ATTEMPTS} tries")


@pytest.mark.timeout(3600)
def test_a_full_queue_is_waited_out_at_a_long_deadline(busy_service: RunningService) -> None:
    with HttpPolicy(busy_service.url, api_key=API_KEY, timeout=LIMIT_S, deadline=LIMIT_S) as patient:
        for _ in range(ATTEMPTS):
            threads = _fill_queue(busy_service)
            before = _refused(busy_service)
            try:
                result = patient.infer(OBS, seed=3)
            finally:
                _join(threads)
            refusals = _refused(busy_service) - before  # the patient client's own: nothing else was sent
            if refusals:
                break
        else:
            raise AssertionError(f"never busy in {ATTEMPTS} tries")
    # Answered, after waiting Retry-After (1 s) once per refusal.
    assert result.actions.shape == (1, 2) and result.latency_ms >= 1000 * refusals
