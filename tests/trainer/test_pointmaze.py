"""PointMaze: the BFS planner on a small map, the PD controller in the real env, and datasets that load back."""

from __future__ import annotations

import numpy as np
import pytest

from clients.envs import make_env
from trainer.data.loaders import load_offline_dataset
from trainer.datagen.maze_planner import MazeGeometry, WaypointController, distances_to, plan_path
from trainer.datagen.pointmaze import (
    MAZES,
    behaviours_for,
    controller_for,
    generate_pointmaze,
    rollout,
)

U_MAZE = [
    [1, 1, 1, 1, 1],
    [1, 0, 0, 0, 1],
    [1, 1, 1, 0, 1],
    [1, 0, 0, 0, 1],
    [1, 1, 1, 1, 1],
]


def test_plan_path_goes_round_the_u() -> None:
    path = plan_path(U_MAZE, (1, 1), (3, 1))
    assert path == [(1, 1), (1, 2), (1, 3), (2, 3), (3, 3), (3, 2), (3, 1)]
    assert all(U_MAZE[r][c] != 1 for r, c in path)
    # Consecutive cells are neighbours: the path never jumps a wall.
    assert all(abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 for a, b in zip(path, path[1:], strict=False))
    assert distances_to(U_MAZE, (3, 1))[(1, 1)] == 6


def test_plan_path_refuses_a_wall_goal() -> None:
    with pytest.raises(ValueError, match="wall"):
        plan_path(U_MAZE, (1, 1), (2, 1))


def test_geometry_round_trips_cells() -> None:
    geometry = MazeGeometry(U_MAZE)
    for cell in [(1, 1), (1, 3), (3, 2)]:
        assert geometry.xy_to_cell(geometry.cell_to_xy(cell)) == cell


def test_waypoint_is_the_next_cell_then_the_goal() -> None:
    geometry = MazeGeometry(U_MAZE)
    controller = WaypointController(geometry)
    goal = geometry.cell_to_xy((3, 1)) + np.array([0.1, -0.1])
    start = geometry.cell_to_xy((1, 1))
    np.testing.assert_allclose(controller.waypoint(start, goal), geometry.cell_to_xy((1, 2)))
    np.testing.assert_allclose(controller.waypoint(geometry.cell_to_xy((3, 2)), goal), goal)
    action = controller.act(start, np.zeros(2), goal)
    assert action.shape == (2,) and np.all(np.abs(action) <= 1.0)


@pytest.mark.parametrize("maze", sorted(MAZES))
def test_pd_controller_reaches_the_goal(maze: str) -> None:
    env = make_env(MAZES[maze])
    controller = controller_for(env)
    rng = np.random.default_rng(0)
    for seed in range(3):
        record = rollout(env, controller, "expert", seed, rng, noise=0.0)
        final = record.observations["achieved_goal"][-1]
        goal = record.observations["desired_goal"][-1]
        assert np.linalg.norm(final - goal) <= 0.45, (maze, seed, final, goal)
        assert record.rewards.sum() > 0
    env.close()


def test_mixed_dataset_loads_back_with_spaces_scores_and_a_return_mix(tmp_path) -> None:
    episodes, seed = 12, 3
    path = generate_pointmaze(
        str(tmp_path / "maze"),
        maze="umaze",
        variant="mixed",
        episodes=episodes,
        seed=seed,
        ref_episodes=4,
        progress=False,
    )
    data = load_offline_dataset(str(path))
    assert data.env_id == "PointMaze_UMaze-v3"
    assert len(data.episodes) == episodes
    # Flattened dict observation: achieved_goal (2), desired_goal (2), observation (4), in sorted key order.
    assert data.obs_keys == ["achieved_goal", "desired_goal", "observation"]
    assert (data.obs_dim, data.act_dim) == (8, 2)
    assert data.action_low == [-1.0, -1.0] and data.action_high == [1.0, 1.0]
    assert data.ref_min_score is not None and data.ref_max_score is not None
    assert data.ref_max_score > data.ref_min_score
    # Minari keeps N+1 observations; the loader trains on the first N.
    assert all(len(e.observations) == len(e.actions) == 300 for e in data.episodes)
    behaviours = behaviours_for("mixed", episodes, np.random.default_rng(seed))
    returns = np.array([e.total_reward for e in data.episodes])
    goal_directed = returns[[b != "wander" for b in behaviours]]
    wandering = returns[[b == "wander" for b in behaviours]]
    assert len(goal_directed) and len(wandering)
    assert wandering.mean() < 0.5 * goal_directed.mean()


@pytest.mark.parametrize("variant", ["expert", "noisy"])
def test_goal_directed_datasets_beat_the_random_reference(tmp_path, variant: str) -> None:
    path = generate_pointmaze(
        str(tmp_path / variant),
        maze="umaze",
        variant=variant,
        episodes=3,
        seed=0,
        ref_episodes=3,
        progress=False,
    )
    data = load_offline_dataset(str(path))
    assert data.dataset_id == f"irvs/pointmaze/umaze-{variant}-v0"
    assert (data.obs_dim, data.act_dim) == (8, 2)
    returns = np.array([e.total_reward for e in data.episodes])
    assert returns.mean() > data.ref_min_score
