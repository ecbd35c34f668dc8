"""The in-process policy and the sim adapter on the didactic room, and dict-observation flattening."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients.envs import FOUR_GOAL_ROOM, make_env
from clients.envs.four_goal_room import BEST_GOAL
from clients.local import LocalPolicy
from clients.policy import ActResult, as_observation_batch
from clients.rollout import RolloutSettings, request_seed, run_episodes
from clients.sim import plot_paths
from service.protocol.observations import flatten_observation


@pytest.fixture(scope="module")
def local_irvs(tiny_models: dict[str, Path]) -> LocalPolicy:
    return LocalPolicy(tiny_models["irvs"])


def test_local_policy_is_deterministic_under_a_seed(local_irvs: LocalPolicy) -> None:
    obs = np.array([[0.0, 0.0], [0.5, -0.5]], dtype=np.float32)
    first = local_irvs.infer(obs, seed=3)
    again = local_irvs.infer(obs, seed=3)
    other = local_irvs.infer(obs, seed=4)
    card = local_irvs.card()
    assert first.actions.shape == (2, card["act_dim"]) and first.returns.shape == (2,)
    np.testing.assert_array_equal(first.actions, again.actions)
    assert not np.array_equal(first.actions, other.actions)
    assert (first.actions >= np.array(card["action_low"]) - 1e-6).all()
    assert (first.actions <= np.array(card["action_high"]) + 1e-6).all()


def test_sim_adapter_finishes_didactic_episodes(local_irvs: LocalPolicy, tmp_path: Path) -> None:
    report = run_episodes(
        local_irvs,
        FOUR_GOAL_ROOM,
        local_irvs.card(),
        RolloutSettings(episodes=3, seed=5, record_paths=True, progress=False),
    )
    assert report.episodes == 3 and len(report.results) == 3
    for result in report.results:
        assert 1 <= result.steps <= 50 and len(result.path) == result.steps + 1
        # The room's success is reaching the +1 goal, as the env's own flag says.
        assert result.success == (result.outcome == BEST_GOAL)
    assert report.success_rate == np.mean([r.success for r in report.results]) and report.latency_p50_ms > 0
    again = run_episodes(
        local_irvs, FOUR_GOAL_ROOM, local_irvs.card(), RolloutSettings(episodes=3, seed=5, progress=False)
    )
    assert [r.total_return for r in again.results] == [r.total_return for r in report.results]
    assert plot_paths(report, tmp_path / "paths.png").stat().st_size > 1000


def test_sim_adapter_refuses_an_env_of_another_width(local_irvs: LocalPolicy) -> None:
    card = {**local_irvs.card(), "obs_dim": 5}
    with pytest.raises(ValueError, match="obs_dim 5"):
        run_episodes(local_irvs, FOUR_GOAL_ROOM, card, RolloutSettings(episodes=1, progress=False))


class RecordingPolicy:
    """A policy that acts zero and keeps every observation row it was asked about."""

    def __init__(self, act_dim: int) -> None:
        self.act_dim = act_dim
        self.rows: list[np.ndarray] = []

    def infer(self, observations: Any, **settings: Any) -> ActResult:
        batch = as_observation_batch(observations)
        self.rows.extend(batch)
        return ActResult(np.zeros((len(batch), self.act_dim), np.float32), None, None, "recording")

    def reset(self) -> None:
        pass


def test_dict_observations_are_flattened_in_the_card_order() -> None:
    env_id = "PointMaze_UMaze-v3"
    # Not the sorted order: the card's order must win.
    keys = ["observation", "desired_goal"]
    card = {"obs_dim": 6, "obs_keys": keys, "env_id": env_id}
    policy = RecordingPolicy(act_dim=2)
    settings = RolloutSettings(episodes=1, seed=11, progress=False, env_kwargs={"max_episode_steps": 3})
    report = run_episodes(policy, env_id, card, settings)
    assert report.results[0].steps == 3 and len(policy.rows) == 3
    env = make_env(env_id, max_episode_steps=3)
    obs, _ = env.reset(seed=11)
    expected = np.concatenate([obs["observation"], obs["desired_goal"]]).astype(np.float32)
    np.testing.assert_array_equal(policy.rows[0], expected)
    np.testing.assert_array_equal(policy.rows[0], flatten_observation(obs, keys))
    env.close()


def test_request_seeds_differ_per_step_and_episode() -> None:
    seeds = {request_seed(0, (e, s)) for e in range(5) for s in range(50)}
    assert len(seeds) == 250 and request_seed(1, (2, 3)) == request_seed(1, (2, 3))
    # A lockstep call over several rows has a seed of its own, fixed by every row's (episode, step).
    assert request_seed(1, (2, 3), (4, 0)) not in {request_seed(1, (2, 3)), request_seed(1, (4, 0))}


def test_max_hz_caps_the_step_rate(local_irvs: LocalPolicy) -> None:
    report = run_episodes(
        local_irvs,
        FOUR_GOAL_ROOM,
        local_irvs.card(),
        RolloutSettings(episodes=1, max_hz=100.0, progress=False),
    )
    # The cap is an upper bound (sleeping never returns early); how far below it a loaded machine runs is not
    # the code's doing.
    assert report.steps_per_s <= 100.0 * 1.05
