"""The left-most-goal navigation task of the IRvS paper (section 5.1).

A point in D dimensions moves by linear dynamics s' = s + a, a in [-2, 2]^D (wide enough to cross the start box
[-1, 1]^D to any test goal in one step). Each episode draws a start uniformly in [-1, 1]^D and two goals uniformly
in [-r, r]^D (r = `goal_radius`, 0.1 in training; the extrapolation test raises it). The observation is
(position, goal 1, goal 2), 3 * D numbers. The left-most goal g* is the one with the smaller first coordinate;
the optimal action is g* - s.

Discontinuity (`delta`): instead of drawing goal 2 independently, its first coordinate is goal 1's plus
U(-delta, delta), so which goal is left-most flips under tiny changes of the state.

An episode and a success, the same for every method:
    * a goal is reached when, after a step, the position lies within `tolerance * sqrt(D)` (Euclidean) of it;
      the tolerance scales with sqrt(D) so that it is `tolerance` per coordinate in every dimension;
    * reaching a goal ends the episode (terminated); within reach of both, the nearer one counts;
    * reward 1 when the reached goal is the left-most one, 0 otherwise (also 0 on every other step);
    * success (info["is_success"]) = the left-most goal was reached; the episode is truncated after
      `max_episode_steps` steps (5 by registration) otherwise.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

# Per-coordinate reach tolerance: the Euclidean reach radius is TOLERANCE * sqrt(D).
TOLERANCE = 0.01
# Half-width of the start box and of the action box.
START_RADIUS = 1.0
ACTION_BOUND = 2.0


def leftmost_index(goals: np.ndarray) -> np.ndarray:
    """Index (0 or 1) of the goal with the smaller first coordinate; goals [..., 2, D]. Ties go to goal 0."""
    return (goals[..., 1, 0] < goals[..., 0, 0]).astype(np.int64)


def sample_goals(
    rng: np.random.Generator, dim: int, radius: float, delta: float | None, size: int | None = None
) -> np.ndarray:
    """Two goals uniform in [-radius, radius]^dim, shape [2, dim] (or [size, 2, dim]); with `delta`, goal 2's
    first coordinate is goal 1's plus U(-delta, delta)."""
    shape = (2, dim) if size is None else (size, 2, dim)
    goals = rng.uniform(-radius, radius, size=shape)
    if delta is not None:
        offset = rng.uniform(-delta, delta, size=shape[:-2])
        goals[..., 1, 0] = goals[..., 0, 0] + offset
    return goals


class LeftmostGoalEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(
        self,
        dim: int = 2,
        delta: float | None = None,
        goal_radius: float = 0.1,
        tolerance: float = TOLERANCE,
    ) -> None:
        if dim < 1:
            raise ValueError(f"dim must be >= 1, got {dim}")
        if delta is not None and delta < 0:
            raise ValueError(f"delta must be >= 0 (or None for independent goals), got {delta}")
        if goal_radius <= 0 or tolerance <= 0:
            raise ValueError(f"goal_radius and tolerance must be > 0, got {goal_radius}, {tolerance}")
        self.dim = int(dim)
        self.delta = None if delta is None else float(delta)
        self.goal_radius = float(goal_radius)
        self.tolerance = float(tolerance)
        self.reach_radius = self.tolerance * np.sqrt(self.dim)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(3 * self.dim,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-ACTION_BOUND, ACTION_BOUND, shape=(self.dim,), dtype=np.float32)
        self._pos = np.zeros(self.dim)
        self._goals = np.zeros((2, self.dim))

    @property
    def goals(self) -> np.ndarray:
        return self._goals.copy()

    @property
    def leftmost(self) -> int:
        return int(leftmost_index(self._goals))

    def _obs(self) -> np.ndarray:
        return np.concatenate([self._pos, self._goals.ravel()]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """Options: "goal_radius" (test goals from a wider box), "position" and "goals" ([2, D]) to place them."""
        super().reset(seed=seed)
        options = options or {}
        radius = float(options.get("goal_radius", self.goal_radius))
        # Draw both first, so a seed gives the same start whatever the goal radius.
        self._pos = self.np_random.uniform(-START_RADIUS, START_RADIUS, size=self.dim)
        self._goals = sample_goals(self.np_random, self.dim, radius, self.delta)
        if "position" in options:
            self._pos = self._checked(options["position"], (self.dim,), "position")
        if "goals" in options:
            self._goals = self._checked(options["goals"], (2, self.dim), "goals")
        return self._obs(), {"goal": -1, "leftmost": self.leftmost}

    def _checked(self, value: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape != shape or not np.all(np.isfinite(arr)):
            raise ValueError(
                f"reset option {name!r} must be a finite array of shape {shape}, got {arr.shape}"
            )
        return arr.copy()

    def step(self, action: np.ndarray):
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(self.dim), -ACTION_BOUND, ACTION_BOUND)
        self._pos = self._pos + action
        distance = np.linalg.norm(self._goals - self._pos, axis=1)
        nearest = int(np.argmin(distance))
        reached = nearest if distance[nearest] <= self.reach_radius else -1
        success = reached == self.leftmost
        info = {"goal": reached, "leftmost": self.leftmost, "is_success": success}
        return self._obs(), float(success), reached >= 0, False, info


def behaviour_actions(
    position: np.ndarray, goal: np.ndarray, noise: float, rng: np.random.Generator
) -> np.ndarray:
    """The data-collecting policy for a batch [B, D]: the straight jump to its goal plus Gaussian noise whose std
    per coordinate is `noise * ||g - s|| / sqrt(D)`, so each jump misses by about `noise` times the distance left
    and the next one corrects it (the data covers every distance scale near the goal). Clipped to the action box."""
    displacement = goal - position
    scale = noise * np.linalg.norm(displacement, axis=-1, keepdims=True) / np.sqrt(position.shape[-1])
    action = displacement + scale * rng.standard_normal(position.shape)
    return np.clip(action, -ACTION_BOUND, ACTION_BOUND)
