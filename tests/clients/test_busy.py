"""Retry-After, deadlines and the API key, against a service whose queue holds one request."""

from __future__ import annotations

import asyncio
import threading
import time

import httpx
import numpy as np
import pytest

from clients.errors import ServiceBusyError, ServiceError
from clients.http import AsyncHttpPolicy, HttpPolicy
from tests.clients.conftest import API_KEY, SLOW, RunningService

OBS = np.zeros((1, 2), dtype=np.float32)


def test_the_api_key_is_sent_and_a_missing_one_is_a_typed_error(busy_service: RunningService) -> None:
    with HttpPolicy(busy_service.url) as anonymous, pytest.raises(ServiceError) as caught:
        anonymous.infer(OBS)
    assert caught.value.status == 401
    with HttpPolicy(busy_service.url, api_key=API_KEY) as policy:
        assert policy.infer(OBS, seed=0).actions.shape == (1, 2)
        assert policy.card()["obs_dim"] == 2


def _fill_queue(service: RunningService) -> list[threading.Thread]:
    """Two slow requests: one in the sampler, one waiting, so the queue (limit 1) is full for ~1 s."""
    threads = []
    for seed in range(2):
        policy = HttpPolicy(service.url, api_key=API_KEY, timeout=30.0)
        thread = threading.Thread(target=policy.infer, args=(OBS,), kwargs={"seed": seed, **SLOW})
        thread.start()
        threads.append(thread)
        time.sleep(0.1)
    headers = {"Authorization": f"Bearer {API_KEY}"}
    end = time.monotonic() + 30.0
    while time.monotonic() < end:  # until the service itself says it is full
        probe = httpx.post(f"{service.url}/act", json={"observations": OBS.tolist()}, headers=headers)
        if probe.status_code == 503:
            assert probe.headers["retry-after"] == "1"
            return threads
        time.sleep(0.02)
    raise AssertionError("the queue never filled")


def test_a_full_queue_raises_busy_at_a_short_deadline_and_is_waited_out_at_a_long_one(
    busy_service: RunningService,
) -> None:
    threads = _fill_queue(busy_service)
    hurried = HttpPolicy(busy_service.url, api_key=API_KEY, deadline=0.5)
    with hurried, pytest.raises(ServiceBusyError) as caught:
        hurried.infer(OBS)
    # Retry-After (1 s) is past the 0.5 s deadline: give up after the first try instead of sleeping through it.
    assert caught.value.retry_after == 1.0 and "after 1 tries" in str(caught.value)

    async def hurried_async() -> None:
        async with AsyncHttpPolicy(busy_service.url, api_key=API_KEY, deadline=0.5) as policy:
            await policy.infer(OBS)

    with pytest.raises(ServiceBusyError):
        asyncio.run(hurried_async())
    with HttpPolicy(busy_service.url, api_key=API_KEY, timeout=300.0, deadline=300.0) as patient:
        result = patient.infer(OBS, seed=3)
    # It was answered after at least one Retry-After wait.
    assert result.actions.shape == (1, 2) and result.latency_ms >= 1000
    for thread in threads:
        thread.join(timeout=20)
