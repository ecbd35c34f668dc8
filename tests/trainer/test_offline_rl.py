"""d3rlpy baselines on tiny data: the replay buffer holds the project loader's episodes, the algorithms see the
project's units, a CPU budget ends a run with its curve points saved, and the same rollout code evaluates them."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("d3rlpy")

from trainer.config import DataConfig  # noqa: E402
from trainer.data.loaders import load_offline_dataset  # noqa: E402
from trainer.data.transitions import build_transitions  # noqa: E402
from trainer.datagen.pointmaze import generate_pointmaze  # noqa: E402
from trainer.evaluate import evaluate  # noqa: E402
from trainer.offline_rl import (  # noqa: E402
    D3RLPY_ALGOS,
    META_FILE,
    load_d3rlpy_policy,
    make_algo,
    replay_buffer,
    train_for,
)


@pytest.fixture(scope="module")
def maze(tmp_path_factory):
    out = tmp_path_factory.mktemp("maze")
    return load_offline_dataset(str(generate_pointmaze(str(out), episodes=4, ref_episodes=1, progress=False)))


def test_replay_buffer_holds_the_loaders_episodes(maze) -> None:
    buffer = replay_buffer(maze)
    assert len(buffer.episodes) == len(maze.episodes)
    for ours, theirs in zip(maze.episodes, buffer.episodes, strict=True):
        # Same states the actions were taken in: no off-by-one against Minari's extra reset observation.
        np.testing.assert_array_equal(theirs.observations, ours.observations.astype(np.float32))
        np.testing.assert_array_equal(theirs.actions, ours.actions)
        assert theirs.rewards.sum() == pytest.approx(ours.total_reward)
    # A time-limited episode's last step has no next state: d3rlpy leaves it out of the TD transitions.
    assert buffer.transition_count == sum(len(e) - (0 if e.terminated else 1) for e in maze.episodes)


def test_algorithms_use_the_projects_units(maze) -> None:
    norm = build_transitions(maze, DataConfig()).normalization
    for name in D3RLPY_ALGOS:
        algo = make_algo(name, norm)
        np.testing.assert_allclose(algo.config.observation_scaler.mean, norm.obs_mean, rtol=1e-6)
        np.testing.assert_allclose(algo.config.observation_scaler.std, norm.obs_std, rtol=1e-6)
        np.testing.assert_allclose(algo.config.action_scaler.minimum, norm.action_low, rtol=1e-6)
        np.testing.assert_allclose(algo.config.action_scaler.maximum, norm.action_high, rtol=1e-6)
        assert algo.config.reward_scaler is None
    with pytest.raises(ValueError, match="iql, td3bc, cql"):
        make_algo("sac", norm)


def test_budget_run_saves_points_and_evaluates(maze, tmp_path) -> None:
    run = train_for("td3bc", maze, tmp_path / "run", seed=0, cpu_seconds=0.5, fractions=(0.5,), batch_size=32)
    assert [c["fraction"] for c in run.checkpoints] == [0.5, 1.0]
    assert 0 < run.checkpoints[0]["steps"] <= run.checkpoints[1]["steps"] == run.steps
    assert run.checkpoints[1]["cpu_seconds"] >= 0.5
    meta = json.loads((tmp_path / "run" / META_FILE).read_text())
    assert meta["samples"] == run.steps * 32
    policy = load_d3rlpy_policy(tmp_path / "run")
    first = evaluate(policy, episodes=2, seed=7, progress=False)
    again = evaluate(load_d3rlpy_policy(tmp_path / "run"), episodes=2, seed=7, progress=False)
    assert first.episodes == 2 and first.normalized_score is not None
    # The policy is deterministic and the episodes are seeded: the same run gives the same returns.
    assert [r.total_return for r in first.results] == [r.total_return for r in again.results]
    half = load_d3rlpy_policy(tmp_path / "run", run.checkpoints[0]["file"])
    assert half.step == run.checkpoints[0]["steps"]
    with pytest.raises(ValueError, match="cpu_seconds"):
        train_for("iql", maze, tmp_path / "bad", seed=0, cpu_seconds=0)
