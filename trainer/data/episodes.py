"""Episodes as plain numpy arrays and the return-to-go definitions used by every algorithm."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Episode:
    """One episode: T transitions. `observations` holds the T states the actions were taken in (the final,
    post-episode observation of a Minari episode is dropped before this point)."""

    observations: np.ndarray  # [T, obs_dim] float32
    actions: np.ndarray  # [T, act_dim] float32
    rewards: np.ndarray  # [T] float64
    terminated: bool  # ended by the environment (goal, failure), not a time limit

    def __post_init__(self) -> None:
        t = len(self.actions)
        if self.observations.ndim != 2 or self.actions.ndim != 2 or self.rewards.ndim != 1:
            raise ValueError(
                "an episode needs observations [T, obs_dim], actions [T, act_dim] and rewards [T]; got shapes "
                f"{self.observations.shape}, {self.actions.shape}, {self.rewards.shape}"
            )
        if len(self.observations) != t or len(self.rewards) != t:
            raise ValueError(
                f"mismatched episode lengths: {len(self.observations)} observations, {t} actions, "
                f"{len(self.rewards)} rewards"
            )
        if t == 0:
            raise ValueError("an episode has no transitions")

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def total_reward(self) -> float:
        return float(self.rewards.sum())


def returns_to_go(rewards: np.ndarray, definition: str, max_episode_steps: int | None = None) -> np.ndarray:
    """G_t for every step of one episode.

    ``cumulative``: G_t = sum_{t' >= t} r_t'.
    ``average``:    G_t = sum_{t' >= t} r_t' / (H_max - t), the RvS definition (average future reward over the
                    remaining horizon H_max; an episode that ended early by termination still divides by the
                    full remaining horizon, as if it had received zero reward until the time limit).
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    tail = np.cumsum(rewards[::-1])[::-1]
    if definition == "cumulative":
        return tail
    if definition == "average":
        horizon = max_episode_steps if max_episode_steps is not None else len(rewards)
        if horizon < len(rewards):
            raise ValueError(
                f"max_episode_steps ({horizon}) is shorter than an episode ({len(rewards)} steps)"
            )
        remaining = horizon - np.arange(len(rewards), dtype=np.float64)
        return tail / remaining
    raise ValueError(f"unknown return definition {definition!r}; use 'average' or 'cumulative'")
