"""Scaling between raw units and the model's normalised space. Shared by the trainer (which fits it) and the
service (which de-normalises the sampler's output), so both agree by construction."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

# A dimension whose range is below this is treated as constant: it maps to 0 and back to its value.
MIN_RANGE = 1e-6


@dataclass(frozen=True)
class Normalization:
    # Per-dimension observation mean and standard deviation (observations are standardised).
    obs_mean: tuple[float, ...]
    obs_std: tuple[float, ...]
    # Raw action range mapped to [-1, 1].
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    # Raw return range mapped to [-1, 1].
    return_low: float
    return_high: float

    @classmethod
    def fit(
        cls,
        observations: np.ndarray,
        actions: np.ndarray,
        returns: np.ndarray,
        obs_std_floor: float = 0.0,
    ) -> Normalization:
        """`obs_std_floor` (raw units): a dimension that barely moves in the data is standardised by at least
        this, so a state a little off it is not thousands of standard deviations out (one kitchen coordinate
        with a std of 3.6e-5 reached |z| = 7,491 in a rollout)."""
        if obs_std_floor < 0:
            raise ValueError(f"obs_std_floor must be >= 0, got {obs_std_floor}")
        std = observations.std(axis=0)
        std = np.where(std < MIN_RANGE, 1.0, np.maximum(std, obs_std_floor))
        return cls(
            obs_mean=tuple(float(x) for x in observations.mean(axis=0)),
            obs_std=tuple(float(x) for x in std),
            action_low=tuple(float(x) for x in actions.min(axis=0)),
            action_high=tuple(float(x) for x in actions.max(axis=0)),
            return_low=float(returns.min()),
            return_high=float(returns.max()),
        )

    @staticmethod
    def _scale(low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        centre = (high + low) / 2.0
        half = (high - low) / 2.0
        return centre, np.where(half < MIN_RANGE / 2, 1.0, half)

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        return ((obs - np.asarray(self.obs_mean)) / np.asarray(self.obs_std)).astype(np.float32)

    def normalize_action(self, action: np.ndarray) -> np.ndarray:
        centre, half = self._scale(np.asarray(self.action_low), np.asarray(self.action_high))
        return ((action - centre) / half).astype(np.float32)

    def denormalize_action(self, action: np.ndarray) -> np.ndarray:
        centre, half = self._scale(np.asarray(self.action_low), np.asarray(self.action_high))
        return (np.asarray(action, dtype=np.float64) * half + centre).astype(np.float32)

    def normalize_return(self, ret: np.ndarray) -> np.ndarray:
        centre, half = self._scale(np.asarray(self.return_low), np.asarray(self.return_high))
        return ((ret - centre) / half).astype(np.float32)

    def denormalize_return(self, ret: np.ndarray) -> np.ndarray:
        centre, half = self._scale(np.asarray(self.return_low), np.asarray(self.return_high))
        return (np.asarray(ret, dtype=np.float64) * half + centre).astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> Normalization:
        return cls(
            obs_mean=tuple(raw["obs_mean"]),
            obs_std=tuple(raw["obs_std"]),
            action_low=tuple(raw["action_low"]),
            action_high=tuple(raw["action_high"]),
            return_low=float(raw["return_low"]),
            return_high=float(raw["return_high"]),
        )
