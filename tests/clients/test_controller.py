"""The fixed-rate controller against a real service: it never runs faster than its rate, applies answers that come
in time, and falls back (never applying a late answer, never waiting for one) when the service is made slow.

No speed is assumed: each test measures the service's round trip first and sets the controller's rate from it, so a
busy machine changes the rate, not the outcome."""

from __future__ import annotations

import time

import numpy as np
import pytest

from clients.controller import ControllerConfig, FixedRateController
from clients.http import HttpPolicy
from tests.clients.conftest import RunningService

# The fastest rate the tests run at (the rate drops when the measured round trip asks for it).
MAX_RATE_HZ = 20.0
# A request that takes far longer than an ordinary one (~0.3 s of sampling on an idle 2-core machine).
SLOW = {"steps": 1000, "num_samples": 1024}


def _round_trips_ms(policy: HttpPolicy, count: int, **settings) -> list[float]:
    return [policy.infer(np.zeros((1, 2), np.float32), seed=i, **settings).latency_ms for i in range(count)]


def _rate_for(policy: HttpPolicy) -> float:
    """A rate whose deadline (90% of the period) is three times the slowest of 10 round trips measured now."""
    slowest_s = max(_round_trips_ms(policy, 10)) / 1000.0
    return min(MAX_RATE_HZ, 0.9 / (3.0 * slowest_s))


class Plant:
    """A point that integrates the applied actions; it records what it was given."""

    def __init__(self) -> None:
        self.position = np.zeros(2, dtype=np.float32)
        self.applied: list[np.ndarray] = []

    def get_observation(self) -> np.ndarray:
        return self.position.copy()

    def apply_action(self, action: np.ndarray) -> None:
        self.applied.append(np.array(action, copy=True))
        self.position = np.clip(self.position + 0.05 * action, -1.0, 1.0)


def test_the_loop_keeps_its_rate_and_applies_answers(service: RunningService) -> None:
    plant = Plant()
    with HttpPolicy(service.url, timeout=300.0, deadline=300.0) as policy:
        rate = _rate_for(policy)
        controller = FixedRateController(
            policy, plant.get_observation, plant.apply_action, ControllerConfig(rate, act_dim=2), seed=0
        )
        with controller:
            stats = controller.run(ticks=20)
    # Every tick applies exactly one action, an answer or the fallback.
    assert stats.ticks == 20 and len(plant.applied) == 20 and stats.misses == stats.ticks - stats.applied
    # Absolute tick times: never faster than the rate (no burst to catch up).
    assert stats.achieved_hz <= rate * 1.02
    # With a deadline three times the slowest round trip measured just before, answers come in time.
    assert stats.applied >= 10 and len(stats.latencies_ms) >= stats.applied


def test_dict_observations_are_flattened_in_the_given_key_order(service: RunningService) -> None:
    plant = Plant()
    seen: list[np.ndarray] = []

    class Recording(HttpPolicy):
        def infer(self, observations, **settings):
            seen.append(np.array(observations))
            return super().infer(observations, **settings)

    def observe() -> dict:
        x, y = plant.get_observation()
        return {"x": np.array([x]), "y": np.array([y]), "ignored": np.zeros(3)}

    with Recording(service.url, timeout=300.0, deadline=300.0) as policy:
        config = ControllerConfig(_rate_for(policy), act_dim=2, obs_keys=("y", "x"))
        seen.clear()  # the measuring round trips
        with FixedRateController(policy, observe, plant.apply_action, config, seed=0) as controller:
            stats = controller.run(ticks=5)
    assert stats.applied >= 1 and seen[0].shape == (1, 2)
    # The plant starts at the origin: the second observation is the first action's step, as (y, x).
    position = np.clip(0.05 * plant.applied[0], -1.0, 1.0).astype(np.float32)
    np.testing.assert_array_equal(seen[1][0], position[::-1])


@pytest.mark.parametrize("fallback", ["hold", "zero"])
def test_a_slow_service_gets_the_fallback_and_late_answers_are_dropped(
    service: RunningService, fallback: str
) -> None:
    plant = Plant()
    with HttpPolicy(service.url, timeout=300.0, deadline=300.0) as policy:
        rate = _rate_for(policy)
        slow_ms = min(_round_trips_ms(policy, 2, **SLOW))
        # The slow requests must be slower than a deadline: else this test cannot show a miss.
        assert slow_ms / 1000.0 > 2.0 / rate, (
            f"SLOW took {slow_ms:.0f} ms, no slower than 2 periods at {rate:.1f} Hz"
        )
        config = ControllerConfig(rate, act_dim=2, fallback=fallback, max_in_flight=2)
        controller = FixedRateController(policy, plant.get_observation, plant.apply_action, config, seed=0)
        controller.run(ticks=5)
        assert controller.stats.applied >= 1
        held = controller.held_action
        controller.infer_settings.update(SLOW)
        started = time.monotonic()
        stats = controller.run(ticks=10)
        slow_phase_s = time.monotonic() - started
        controller.close(wait=True)  # the slow requests finish here: their answers must still not be applied
    slow_phase = plant.applied[5:]
    assert len(slow_phase) == 10 and stats.ticks == 15
    expected = held if fallback == "hold" else np.zeros(2, dtype=np.float32)
    for action in slow_phase:
        np.testing.assert_array_equal(action, expected)
    assert stats.misses >= 10 and stats.late_dropped >= 1
    # The loop did not wait for the slow answers: waiting would take at least one slow round trip per tick.
    assert stats.achieved_hz <= rate * 1.02 and slow_phase_s < 10 * slow_ms / 1000.0
