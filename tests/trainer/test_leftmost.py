"""The left-most-goal task: dynamics, success rule, the behaviour data's mix, the writers and the experiment
pipeline end to end (tiny sizes)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from clients.envs import LEFTMOST_GOAL, make_env
from clients.envs.leftmost_goal import leftmost_index
from trainer.data.loaders import load_offline_dataset
from trainer.datagen.leftmost import LeftmostSpec, generate_leftmost, rollout_behaviour


def _env(**kwargs):
    return make_env(LEFTMOST_GOAL, **kwargs)


@pytest.mark.parametrize("dim", [1, 2, 5])
def test_dynamics_are_linear_and_the_state_is_position_and_goals(dim: int) -> None:
    env = _env(dim=dim)
    obs, info = env.reset(seed=3)
    assert obs.shape == (3 * dim,)
    pos, goals = obs[:dim].astype(np.float64), obs[dim:].reshape(2, dim)
    assert np.all(np.abs(pos) <= 1.0) and np.all(np.abs(goals) <= 0.1)
    assert info["leftmost"] == int(goals[1, 0] < goals[0, 0])
    action = np.full(dim, 0.3, dtype=np.float32)
    obs2, reward, terminated, truncated, _ = env.step(action)
    np.testing.assert_allclose(obs2[:dim], pos + 0.3, atol=1e-6)
    np.testing.assert_array_equal(obs2[dim:], obs[dim:])  # goals do not move
    # Actions beyond the box are clipped to [-2, 2].
    obs3, *_ = env.step(np.full(dim, 10.0, dtype=np.float32))
    np.testing.assert_allclose(obs3[:dim], obs2[:dim] + 2.0, atol=1e-5)


@pytest.mark.parametrize("dim", [1, 4, 16])
def test_success_is_reaching_the_leftmost_goal_within_a_tolerance_scaled_with_dim(dim: int) -> None:
    env = _env(dim=dim)
    goals = np.zeros((2, dim))
    goals[0, 0], goals[1, 0] = -0.05, 0.05  # goal 0 is the left-most
    reach = 0.01 * np.sqrt(dim)
    unit = np.ones(dim) / np.sqrt(dim)
    start = np.full(dim, 0.5)

    def jump_to(point: np.ndarray):
        env.reset(seed=0, options={"position": start, "goals": goals})
        return env.step((point - start).astype(np.float32))

    _, reward, terminated, _, info = jump_to(goals[0] + 0.9 * reach * unit)
    assert (reward, terminated, info["is_success"], info["goal"]) == (1.0, True, True, 0)
    _, reward, terminated, _, info = jump_to(goals[1] + 0.9 * reach * unit)
    assert (reward, terminated, info["is_success"], info["goal"]) == (0.0, True, False, 1)
    _, reward, terminated, _, info = jump_to(goals[0] + 1.1 * reach * unit)
    assert (reward, terminated, info["goal"]) == (0.0, False, -1)


def test_episode_is_truncated_after_five_steps_and_nearer_goal_wins() -> None:
    env = _env(dim=2)
    env.reset(seed=0, options={"position": [0.9, 0.9], "goals": [[0.0, 0.0], [0.1, 0.0]]})
    for step in range(5):
        _, _, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        assert not terminated
        assert truncated == (step == 4)
    # Both goals within reach: the nearer one counts.
    env.reset(seed=0, options={"position": [0.9, 0.9], "goals": [[0.0, 0.0], [0.01, 0.0]]})
    _, reward, terminated, _, info = env.step(np.array([-0.894, -0.9], dtype=np.float32))
    assert terminated and info["goal"] == 1 and reward == 0.0


def test_delta_ties_the_first_coordinates_and_radius_widens_test_goals() -> None:
    env = _env(dim=3, delta=1e-3)
    wide = _env(dim=2)
    for seed in range(50):
        obs, _ = env.reset(seed=seed)
        goals = obs[3:].reshape(2, 3)
        assert abs(goals[1, 0] - goals[0, 0]) <= 1e-3 + 1e-7
        obs, _ = wide.reset(seed=seed, options={"goal_radius": 1.0})
        assert np.all(np.abs(obs[2:]) <= 1.0)
    spread = np.array([wide.reset(seed=s, options={"goal_radius": 1.0})[0][2:] for s in range(200)])
    assert np.abs(spread).max() > 0.5  # the wider box is used, not the training one


def test_behaviour_data_is_half_optimal_and_the_return_tells_which() -> None:
    spec = LeftmostSpec(dim=2)
    records = rollout_behaviour(spec, 4000, noise=0.1, seed=0, horizon=5)
    returns = np.array([r.rewards.sum() for r in records])
    assert set(np.unique(returns)) <= {0.0, 1.0}
    assert abs(returns.mean() - 0.5) < 0.03  # 4000 episodes: 3 std of a fair coin is 0.024
    assert all(r.terminations[-1] for r in records)  # every behaviour episode reaches its goal
    lengths = np.array([len(r.actions) for r in records])
    assert lengths.min() >= 1 and lengths.max() <= 5 and (lengths > 1).mean() > 0.5

    # The vectorised roll-out follows the environment's own rules: replaying its actions gives the same rewards.
    env = _env(dim=2)
    for record in records[:200]:
        obs0 = record.observations[0].astype(np.float64)
        goals = obs0[2:].reshape(2, 2)
        env.reset(seed=0, options={"position": obs0[:2], "goals": goals})
        for t, action in enumerate(record.actions):
            obs, reward, terminated, truncated, info = env.step(action)
            np.testing.assert_allclose(obs, record.observations[t + 1], atol=1e-6)
            assert reward == record.rewards[t]
            assert terminated == record.terminations[t]
        # Reward iff the behaviour's final goal is the left-most one.
        assert record.rewards.sum() == float(info["goal"] == leftmost_index(goals))


def test_minari_and_hdf5_writers_hold_the_same_episodes(tmp_path) -> None:
    spec = LeftmostSpec(dim=2, delta=1e-2)
    minari_dir = generate_leftmost(str(tmp_path / "minari"), spec=spec, size=60, seed=1)
    h5_file = generate_leftmost(str(tmp_path / "d.hdf5"), spec=spec, size=60, seed=1)
    a = load_offline_dataset(str(minari_dir))
    b = load_offline_dataset(str(h5_file))
    assert a.env_id == b.env_id == LEFTMOST_GOAL
    assert a.env_kwargs == spec.env_kwargs() and a.max_episode_steps == b.max_episode_steps == 5
    assert len(a.episodes) == len(b.episodes) == 60
    for x, y in zip(a.episodes, b.episodes, strict=True):
        np.testing.assert_array_equal(x.observations, y.observations)
        np.testing.assert_array_equal(x.actions, y.actions)
        np.testing.assert_array_equal(x.rewards, y.rewards)


def test_cli_datagen_leftmost(tmp_path, capsys) -> None:
    from trainer.cli import main

    out = tmp_path / "x.hdf5"
    assert main(["datagen", "leftmost", "--dim", "4", "--episodes", "300", "--out", str(out)]) == 0
    data = load_offline_dataset(str(out))
    assert data.obs_dim == 12 and data.act_dim == 4 and len(data.episodes) == 300


def test_experiment_pipeline_writes_tables_plots_and_doc(tmp_path) -> None:
    from trainer.experiments.navigation.configuration import NavigationConfig
    from trainer.experiments.navigation.pipeline import run_navigation
    from trainer.experiments.navigation.report import write_doc

    config = NavigationConfig(
        size=400,
        seeds=(0,),
        selection_seed=None,
        test_episodes=20,
        selection_episodes=10,
        eta_grid=(1.0, 10.0),
        deltas=(1e-4,),
        dims=(2,),
        radii=(0.4,),
        steps=10,
        jobs=1,
        trajectory_starts=3,
    )
    docs = tmp_path / "docs" / "navigation"
    results = run_navigation(tmp_path / "work", docs, config, command="trainer reproduce navigation --x")
    for exp in ("delta", "dim", "radius"):
        row = results[exp]["rows"][0]
        assert set(row["algos"]) == {"irvs", "rvs", "bc"}
        assert 0.0 <= row["algos"]["irvs"]["mean"] <= 1.0
        selection = row["irvs_selection"]
        # The chosen eta_inv is the best-scoring candidate on the selection episodes (ties: the smaller one).
        best = max(selection["scores"].values())
        assert selection["scores"][f"{selection['eta_inv']:g}"] == best
        assert all(float(k) >= selection["eta_inv"] for k, v in selection["scores"].items() if v == best)
    (docs / "notes.md").write_text("A written note.")
    text = write_doc(docs, tmp_path / "docs" / "navigation.md").read_text()
    assert "### Discontinuity" in text and "| 0.0001 |" in text and "A written note." in text
    assert "`trainer reproduce navigation --x`" in text
    for png in ("success.png", "trajectories.png"):
        assert (docs / png).stat().st_size > 10_000
    assert json.loads((docs / "dim.json").read_text())["config"]["test_episodes"] == 20
    # Running one experiment again with the same settings reuses the trained runs and keeps the other files.
    checkpoints = {p: p.stat().st_mtime_ns for p in (tmp_path / "work" / "runs").glob("*/*/checkpoint.pt")}
    again = run_navigation(tmp_path / "work", docs, replace(config, experiments=("dim",)))
    assert set(again) == {"dim"}
    assert {p: p.stat().st_mtime_ns for p in checkpoints} == checkpoints
    assert (docs / "delta.json").is_file()
