"""PointMaze episodes over their maze: where a policy went on each selection episode, and what a failing one did.

An evaluation made with `paths=True` (`protocol.evaluate_cached`) keeps every episode's path (the agent's x, y at
every step). `episode_outcomes` sorts each episode by what its path shows (the goal reached and held, reached
and left, or never reached: pinned in one place, or moving without getting there), measured in maze cells
from the goal, and `plot_paths` draws one panel per evaluation: walls, every path, its start and its goal.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from clients.envs import make_env
from trainer.datagen.maze_planner import MazeGeometry, distances_to

# PointMaze's own success radius: the sparse reward is 1 within it.
GOAL_RADIUS = 0.45
# An episode that never reached the goal is "pinned" when its last `PINNED_STEPS` steps stayed within
# `PINNED_RADIUS` of where they began (a maze cell is 1 wide): it stopped, at a wall or in the open.
PINNED_STEPS = 150
PINNED_RADIUS = 0.25
OUTCOMES = ("held the goal", "reached, then left", "pinned short of the goal", "moving, never reached")


@dataclass(frozen=True)
class Maze:
    geometry: MazeGeometry
    # The goal (x, y) of each episode, in episode order.
    goals: np.ndarray


def load_maze(env_id: str, seed: int, episodes: int) -> Maze:
    """The maze of `env_id` and the goals its resets draw on env seeds seed .. seed + episodes - 1 (the goal is
    in the observation the policy saw; the evaluation keeps only the path)."""
    env = make_env(env_id)
    try:
        maze = env.unwrapped.maze
        geometry = MazeGeometry([list(row) for row in maze.maze_map], float(maze.maze_size_scaling))
        goals = [
            np.asarray(env.reset(seed=seed + i)[0]["desired_goal"], dtype=float) for i in range(episodes)
        ]
    finally:
        env.close()
    return Maze(geometry, np.stack(goals))


def episode_outcomes(evaluation: dict[str, Any], maze: Maze) -> list[dict[str, Any]]:
    """Per episode: its return, its outcome (one of OUTCOMES), the first step at the goal, and its distance to
    the goal in maze cells (shortest path through free cells) at the start and at the end."""
    out = []
    for path, goal, ret in zip(evaluation["paths"], maze.goals, evaluation["returns"], strict=True):
        xy = np.asarray(path, dtype=float)
        near = np.linalg.norm(xy - goal, axis=1) < GOAL_RADIUS
        distance = distances_to(maze.geometry.maze_map, maze.geometry.xy_to_cell(goal))
        tail = xy[-PINNED_STEPS:]
        pinned = bool(np.linalg.norm(tail - tail[0], axis=1).max() < PINNED_RADIUS)
        if near[-1]:
            outcome = OUTCOMES[0]
        elif near.any():
            outcome = OUTCOMES[1]
        else:
            outcome = OUTCOMES[2] if pinned else OUTCOMES[3]
        out.append(
            {
                "return": float(ret),
                "outcome": outcome,
                "first_at_goal": int(np.argmax(near)) if near.any() else None,
                "cells_at_start": distance.get(maze.geometry.xy_to_cell(xy[0])),
                "cells_at_end": distance.get(maze.geometry.xy_to_cell(xy[-1])),
            }
        )
    return out


def outcome_counts(episodes: list[dict[str, Any]]) -> dict[str, int]:
    counts = Counter(e["outcome"] for e in episodes)
    return {name: counts.get(name, 0) for name in OUTCOMES}


def plot_paths(panels: list[tuple[str, dict[str, Any]]], maze: Maze, out: Path, *, columns: int = 3) -> Path:
    """One panel per (title, evaluation with paths): the maze's walls, each episode's path coloured by its
    outcome, its start (black dot) and its goal (star), into a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = dict(zip(OUTCOMES, ("tab:green", "tab:olive", "tab:red", "tab:orange"), strict=True))
    rows = -(-len(panels) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.6 * columns, 3.4 * rows), squeeze=False)
    geometry = maze.geometry
    walls = [(r, c) for r, row in enumerate(geometry.maze_map) for c, v in enumerate(row) if v == 1]
    half = geometry.scaling / 2
    for ax, (title, evaluation) in zip(axes.flat, panels, strict=False):
        for cell in walls:
            x, y = geometry.cell_to_xy(cell)
            ax.add_patch(plt.Rectangle((x - half, y - half), 2 * half, 2 * half, color="0.75", lw=0))
        episodes = episode_outcomes(evaluation, maze)
        for path, goal, episode in zip(evaluation["paths"], maze.goals, episodes, strict=True):
            xy = np.asarray(path, dtype=float)
            colour = colours[episode["outcome"]]
            ax.plot(xy[:, 0], xy[:, 1], color=colour, lw=0.8, alpha=0.75)
            ax.plot(xy[0, 0], xy[0, 1], "k.", ms=4)
            ax.plot(goal[0], goal[1], "*", color=colour, ms=9, mec="k", mew=0.4)
        ax.set_title(title, fontsize=8)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.autoscale_view()
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    handles = [plt.Line2D([], [], color=c, lw=2) for c in colours.values()]
    fig.legend(handles, OUTCOMES, loc="lower center", ncol=len(OUTCOMES), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
