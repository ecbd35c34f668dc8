"""What a PointMaze episode did, from its path alone: held the goal, reached then left, pinned short of it, or
moving without reaching it; distances in maze cells; the walls an agent touches."""

import numpy as np

from trainer.datagen.maze_planner import MazeGeometry
from trainer.experiments.robotic.maze_actions import touched_walls
from trainer.experiments.robotic.maze_paths import (
    OUTCOMES,
    PINNED_STEPS,
    Maze,
    episode_outcomes,
    outcome_counts,
)

# A 5 x 5 map (walls 1): one corridor from the left column across the top row.
MAP = [
    [1, 1, 1, 1, 1],
    [1, 0, 0, 0, 1],
    [1, 0, 1, 1, 1],
    [1, 0, 1, 1, 1],
    [1, 1, 1, 1, 1],
]


def test_outcomes_from_paths() -> None:
    geometry = MazeGeometry(MAP, 1.0)
    goal = geometry.cell_to_xy((1, 3))
    start = geometry.cell_to_xy((3, 1))
    steps = 2 * PINNED_STEPS

    def line(a: np.ndarray, b: np.ndarray, n: int) -> list[list[float]]:
        return [list(a + (b - a) * t) for t in np.linspace(0.0, 1.0, n)]

    corner = geometry.cell_to_xy((1, 1))
    held = line(start, corner, steps // 2) + line(corner, goal, steps // 2)
    left = held + line(goal, corner, steps // 2)
    pinned = line(start, start + 0.3, 20) + [list(start + 0.3)] * steps
    # Back and forth along the left column, never within the goal's radius.
    moving = [list(start + [0.0, 1.8 * abs(np.sin(t / 20))]) for t in range(steps)]
    evaluation = {"paths": [held, left, pinned, moving], "returns": [10.0, 3.0, 0.0, 0.0]}
    maze = Maze(geometry, np.stack([goal] * 4))
    got = episode_outcomes(evaluation, maze)
    assert [e["outcome"] for e in got] == list(OUTCOMES)
    assert [e["cells_at_start"] for e in got] == [4, 4, 4, 4]
    assert [e["cells_at_end"] for e in got] == [0, 2, 4, got[3]["cells_at_end"]]
    assert got[0]["first_at_goal"] is not None and got[2]["first_at_goal"] is None
    assert outcome_counts(got) == dict.fromkeys(OUTCOMES, 1)


def test_touched_walls() -> None:
    maze = Maze(MazeGeometry(MAP, 1.0), np.zeros((1, 2)))
    x, y = maze.geometry.cell_to_xy((1, 1))
    # The corner cell (1, 1): walls to the north and the west, open to the east and the south.
    assert touched_walls(np.array([x - 0.35, y + 0.35]), maze) == ["N", "W"]
    assert touched_walls(np.array([x, y]), maze) == []
    assert touched_walls(np.array([x + 0.45, y]), maze) == []
