"""The didactic four-goal room of the IRvS paper (section 3.2).

A point in the room [-1, 1]^2 moves by linear dynamics s' = clip(s + step * a, room), a in [-1, 1]^2. Goals sit
at the four corners; reaching one (within `goal_radius`) ends the episode with that goal's reward and nothing
else is rewarded. Episodes start uniformly in the start region [-start, start]^2 and are truncated at the time
limit (50 steps by registration). The +1 goal is the top-right corner, so the optimal first action points at
angle pi/4.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

# Corner positions and their rewards, indexed by goal id.
GOALS = np.array([[1.0, 1.0], [-1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])
GOAL_REWARDS = np.array([1.0, 0.5, -0.25, -1.0])
BEST_GOAL = int(np.argmax(GOAL_REWARDS))


class FourGoalRoomEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, step_size: float = 0.1, goal_radius: float = 0.15, start_radius: float = 0.1) -> None:
        if step_size <= 0 or goal_radius <= 0 or start_radius < 0:
            raise ValueError(
                f"step_size and goal_radius must be > 0 and start_radius >= 0, got "
                f"{step_size}, {goal_radius}, {start_radius}"
            )
        self.step_size = step_size
        self.goal_radius = goal_radius
        self.start_radius = start_radius
        self.observation_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._pos = np.zeros(2)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options and "position" in options:
            self._pos = np.clip(np.asarray(options["position"], dtype=np.float64), -1.0, 1.0)
        else:
            self._pos = self.np_random.uniform(-self.start_radius, self.start_radius, size=2)
        return self._pos.astype(np.float32), {"goal": -1}

    def step(self, action: np.ndarray):
        action = np.clip(np.asarray(action, dtype=np.float64).ravel(), -1.0, 1.0)
        self._pos = np.clip(self._pos + self.step_size * action, -1.0, 1.0)
        distance = np.linalg.norm(GOALS - self._pos, axis=1)
        reached = int(np.argmin(distance)) if distance.min() <= self.goal_radius else -1
        reward = float(GOAL_REWARDS[reached]) if reached >= 0 else 0.0
        info = {"goal": reached, "is_success": reached == BEST_GOAL}
        return self._pos.astype(np.float32), reward, reached >= 0, False, info


def behaviour_action(position: np.ndarray, goal: int, noise: float, rng: np.random.Generator) -> np.ndarray:
    """The data-collecting policy: full speed toward its goal plus Gaussian noise, clipped to the action box."""
    direction = GOALS[goal] - position
    direction = direction / max(np.linalg.norm(direction), 1e-8)
    return np.clip(direction + noise * rng.standard_normal(2), -1.0, 1.0).astype(np.float32)
