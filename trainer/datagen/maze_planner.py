"""A waypoint planner over maze cells and a PD controller that follows it: the recipe D4RL's maze2d data was made
with (a planner over the grid, a = kp·(target − position) − kd·velocity, clipped to the action box).

Pure numpy over the maze's 0/1 map, so it can be tested on a small map without MuJoCo.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

Cell = tuple[int, int]

# The four moves between neighbouring cells (row, column).
MOVES: tuple[Cell, ...] = ((-1, 0), (1, 0), (0, -1), (0, 1))


def free_cells(maze_map: Sequence[Sequence[int | str]]) -> set[Cell]:
    """Cells that are not walls (a wall is the integer 1; 0 and the 'r'/'g'/'c' markers are free)."""
    return {(r, c) for r, row in enumerate(maze_map) for c, v in enumerate(row) if v != 1}


def distances_to(maze_map: Sequence[Sequence[int | str]], goal: Cell) -> dict[Cell, int]:
    """Breadth-first distances (in cell moves) from every reachable free cell to `goal`."""
    cells = free_cells(maze_map)
    if goal not in cells:
        raise ValueError(f"goal cell {goal} is a wall or outside the maze (free cells: {sorted(cells)})")
    dist = {goal: 0}
    queue = deque([goal])
    while queue:
        r, c = queue.popleft()
        for dr, dc in MOVES:
            nxt = (r + dr, c + dc)
            if nxt in cells and nxt not in dist:
                dist[nxt] = dist[(r, c)] + 1
                queue.append(nxt)
    return dist


def plan_path(maze_map: Sequence[Sequence[int | str]], start: Cell, goal: Cell) -> list[Cell]:
    """The shortest cell path from `start` to `goal`, both included."""
    dist = distances_to(maze_map, goal)
    if start not in dist:
        raise ValueError(f"start cell {start} cannot reach goal cell {goal}")
    path = [start]
    while path[-1] != goal:
        r, c = path[-1]
        # Ties break in MOVES order, so the path is deterministic.
        path.append(min(((r + dr, c + dc) for dr, dc in MOVES), key=lambda n: dist.get(n, 1 << 30)))
    return path


@dataclass
class MazeGeometry:
    """Maps between cell (row, column) and the simulator's x, y (the same formulas as gymnasium-robotics' Maze)."""

    maze_map: list[list[int | str]]
    scaling: float = 1.0

    @property
    def x_center(self) -> float:
        return len(self.maze_map[0]) / 2 * self.scaling

    @property
    def y_center(self) -> float:
        return len(self.maze_map) / 2 * self.scaling

    def cell_to_xy(self, cell: Cell) -> np.ndarray:
        return np.array(
            [(cell[1] + 0.5) * self.scaling - self.x_center, self.y_center - (cell[0] + 0.5) * self.scaling]
        )

    def xy_to_cell(self, xy: np.ndarray) -> Cell:
        return (
            int(np.floor((self.y_center - xy[1]) / self.scaling)),
            int(np.floor((xy[0] + self.x_center) / self.scaling)),
        )


@dataclass
class WaypointController:
    """Head for the centre of the next cell on the shortest path to the target, then for the target itself."""

    geometry: MazeGeometry
    # PD gains of a = kp·(waypoint − position) − kd·velocity (D4RL's maze2d controller: 10 and 1).
    kp: float = 10.0
    kd: float = 1.0
    action_low: float = -1.0
    action_high: float = 1.0

    def __post_init__(self) -> None:
        self._cached_goal: Cell | None = None
        self._dist: dict[Cell, int] = {}

    def waypoint(self, position: np.ndarray, target: np.ndarray) -> np.ndarray:
        goal_cell = self.geometry.xy_to_cell(target)
        if goal_cell != self._cached_goal:
            self._dist = distances_to(self.geometry.maze_map, goal_cell)
            self._cached_goal = goal_cell
        cell = self.geometry.xy_to_cell(position)
        if cell == goal_cell or cell not in self._dist:
            return np.asarray(target, dtype=np.float64)
        r, c = cell
        nxt = min(((r + dr, c + dc) for dr, dc in MOVES), key=lambda n: self._dist.get(n, 1 << 30))
        if nxt == goal_cell:
            return np.asarray(target, dtype=np.float64)
        return self.geometry.cell_to_xy(nxt)

    def act(self, position: np.ndarray, velocity: np.ndarray, target: np.ndarray) -> np.ndarray:
        waypoint = self.waypoint(position, target)
        action = self.kp * (waypoint - position) - self.kd * np.asarray(velocity)
        return np.clip(action, self.action_low, self.action_high)
