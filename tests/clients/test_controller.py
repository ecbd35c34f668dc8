"""The fixed-rate controller against a real service: it keeps its rate, and falls back (never applying a late
answer) when the service is made slow."""

from __future__ import annotations

import numpy as np
import pytest

from clients.controller import ControllerConfig, FixedRateController
from clients.http import HttpPolicy
from tests.clients.conftest import RunningService

RATE_HZ = 20.0
# A request that takes far longer than the 45 ms deadline at 20 Hz (~0.3 s of sampling).
SLOW = {"steps": 1000, "num_samples": 1024}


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
    with HttpPolicy(service.url) as policy:
        controller = FixedRateController(
            policy, plant.get_observation, plant.apply_action, ControllerConfig(RATE_HZ, act_dim=2), seed=0
        )
        with controller:
            stats = controller.run(ticks=20)
    summary = stats.summary()
    assert stats.ticks == 20 and len(plant.applied) == 20
    assert summary["achieved_hz"] == pytest.approx(RATE_HZ, rel=0.1)
    assert stats.applied >= 17 and stats.misses == stats.ticks - stats.applied
    assert summary["latency_p50_ms"] < 45.0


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

    with Recording(service.url) as policy:
        config = ControllerConfig(RATE_HZ, act_dim=2, obs_keys=("y", "x"))
        with FixedRateController(policy, observe, plant.apply_action, config, seed=0) as controller:
            stats = controller.run(ticks=5)
    assert stats.applied >= 4 and seen[0].shape == (1, 2)
    # The plant starts at the origin: the second observation is the first action's step, as (y, x).
    position = np.clip(0.05 * plant.applied[0], -1.0, 1.0).astype(np.float32)
    np.testing.assert_array_equal(seen[1][0], position[::-1])


@pytest.mark.parametrize("fallback", ["hold", "zero"])
def test_a_slow_service_gets_the_fallback_and_late_answers_are_dropped(
    service: RunningService, fallback: str
) -> None:
    plant = Plant()
    with HttpPolicy(service.url) as policy:
        config = ControllerConfig(RATE_HZ, act_dim=2, fallback=fallback, max_in_flight=2)
        controller = FixedRateController(policy, plant.get_observation, plant.apply_action, config, seed=0)
        controller.run(ticks=5)
        assert controller.stats.applied >= 3
        held = controller.held_action
        controller.infer_settings.update(SLOW)
        stats = controller.run(ticks=10)
        controller.close(wait=True)  # the slow requests finish here: their answers must still not be applied
    slow_phase = plant.applied[5:]
    assert len(slow_phase) == 10 and stats.ticks == 15
    expected = held if fallback == "hold" else np.zeros(2, dtype=np.float32)
    for action in slow_phase:
        np.testing.assert_array_equal(action, expected)
    assert stats.misses >= 10 and stats.late_dropped >= 1
    # The loop did not wait for the slow answers: it kept (close to) its rate.
    assert stats.summary()["achieved_hz"] == pytest.approx(RATE_HZ, rel=0.15)
