"""Flattening dict observations in a fixed, recorded key order: the trainer flattens datasets with it, the card
records the order, and clients flatten live observations with the same function."""

from __future__ import annotations

from typing import Any

import numpy as np


def flatten_dict_keys(obs: Any, prefix: str = "") -> list[str]:
    """The key order for (nested) dict observations: sorted keys, depth first, joined with '/'."""
    if not isinstance(obs, dict):
        return [prefix] if prefix else []
    keys: list[str] = []
    for key in sorted(obs):
        keys.extend(flatten_dict_keys(obs[key], f"{prefix}/{key}" if prefix else str(key)))
    return keys


def flatten_observations(obs: Any, keys: list[str] | None) -> np.ndarray:
    """A batch: flatten a (nested) dict of [T, ...] arrays in `keys` order into [T, obs_dim] float32."""
    if keys is None:
        arr = np.asarray(obs, dtype=np.float32)
        return arr.reshape(len(arr), -1)
    parts = []
    for key in keys:
        value: Any = obs
        for part in key.split("/"):
            if not isinstance(value, dict) or part not in value:
                raise KeyError(f"observation has no key {key!r} (expected keys: {', '.join(keys)})")
            value = value[part]
        arr = np.asarray(value, dtype=np.float32)
        parts.append(arr.reshape(len(arr), -1))
    return np.concatenate(parts, axis=1)


def flatten_observation(obs: Any, keys: list[str] | None) -> np.ndarray:
    """One observation (dict or array) -> [obs_dim] float32."""
    if keys is None:
        return np.asarray(obs, dtype=np.float32).ravel()
    batched = _add_batch_axis(obs)
    return flatten_observations(batched, keys)[0]


def _add_batch_axis(obs: Any) -> Any:
    if isinstance(obs, dict):
        return {k: _add_batch_axis(v) for k, v in obs.items()}
    return np.asarray(obs)[None]
