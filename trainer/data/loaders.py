"""Read offline datasets into episodes: Minari datasets (by id in the local store, or by folder) and D4RL-style
HDF5 files. Nothing is downloaded: a dataset that is not on disk is an error that says where it was looked for."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import minari
import numpy as np

from service.protocol.observations import flatten_dict_keys, flatten_observations
from trainer.data.episodes import Episode

log = logging.getLogger(__name__)

D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")

# D4RL reference scores (random, expert) for the normalised score 100 * (R - min) / (max - min),
# for datasets that do not record their own.
REFERENCE_SCORES: dict[str, tuple[float, float]] = {
    "kitchen": (0.0, 4.0),
    "maze2d-umaze": (23.85, 161.86),
    "maze2d-medium": (13.13, 277.39),
    "hopper": (-20.27, 3234.3),
    "door": (-56.51, 2880.57),
}


@dataclass
class OfflineDataset:
    """Episodes plus what a policy needs to know about where they came from."""

    episodes: list[Episode]
    # The id the user gave (a Minari id or a path).
    source: str
    # Minari dataset id, or the file name for HDF5.
    dataset_id: str
    # Gymnasium id of the environment the data came from, when recorded.
    env_id: str | None = None
    # Keyword arguments the environment was made with (Minari env spec), when recorded.
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    # Maximum episode steps of the environment, when recorded.
    max_episode_steps: int | None = None
    # Key order used to flatten dict observations (None: observations were flat arrays).
    obs_keys: list[str] | None = None
    # Raw action bounds of the environment's action space, when bounded.
    action_low: list[float] | None = None
    action_high: list[float] | None = None
    # D4RL-style reference scores (random, expert) for the normalised score.
    ref_min_score: float | None = None
    ref_max_score: float | None = None

    @property
    def obs_dim(self) -> int:
        return int(self.episodes[0].observations.shape[1])

    @property
    def act_dim(self) -> int:
        return int(self.episodes[0].actions.shape[1])

    @property
    def num_transitions(self) -> int:
        return sum(len(e) for e in self.episodes)


class DatasetError(ValueError):
    """A dataset is missing or malformed; the message says which and what to do."""


def load_offline_dataset(source: str) -> OfflineDataset:
    """Load `source`: a path to a D4RL-style .hdf5/.h5 file, a path to a Minari dataset folder, or a Minari id
    in the local store ($MINARI_DATASETS_PATH, default ~/.minari/datasets)."""
    if not source:
        raise DatasetError(
            "no dataset given: pass --dataset with a Minari id, a Minari folder or an HDF5 file"
        )
    path = Path(source).expanduser()
    if path.suffix in (".hdf5", ".h5"):
        if not path.is_file():
            raise DatasetError(f"HDF5 dataset {path} does not exist")
        return load_d4rl_hdf5(path)
    if path.exists():
        return load_minari_path(path, source)
    return load_minari_id(source)


# ----------------------------------------------------------------------------------------------- Minari
def _find_minari_data_dir(path: Path) -> Path:
    """A Minari dataset folder holds data/metadata.json; accept the folder, its data/ or a root with one dataset."""
    for candidate in (path, path / "data"):
        if (candidate / "metadata.json").is_file():
            return candidate
    found = sorted(p.parent for p in path.rglob("metadata.json"))
    if len(found) == 1:
        return found[0]
    if not found:
        raise DatasetError(f"{path} is not a Minari dataset: no data/metadata.json inside it")
    names = ", ".join(str(p.relative_to(path)) for p in found[:5])
    raise DatasetError(f"{path} holds {len(found)} Minari datasets ({names}); point at one of them")


def load_minari_path(path: Path, source: str) -> OfflineDataset:
    data_dir = _find_minari_data_dir(path)
    try:
        dataset = minari.MinariDataset(str(data_dir))
    except Exception as exc:  # minari raises many types for a damaged store
        raise DatasetError(f"could not open the Minari dataset at {data_dir}: {exc}") from None
    return _from_minari(dataset, source)


def load_minari_id(dataset_id: str) -> OfflineDataset:
    root = os.environ.get("MINARI_DATASETS_PATH", str(Path.home() / ".minari" / "datasets"))
    try:
        dataset = minari.load_dataset(dataset_id, download=False)
    except FileNotFoundError:
        raise DatasetError(
            f"dataset {dataset_id!r} is neither a file nor a Minari dataset in the local store {root}; "
            "generate one with `trainer datagen`, or set MINARI_DATASETS_PATH to where your datasets live"
        ) from None
    except Exception as exc:
        raise DatasetError(f"could not open the Minari dataset {dataset_id!r} in {root}: {exc}") from None
    return _from_minari(dataset, dataset_id)


def _from_minari(dataset: Any, source: str) -> OfflineDataset:
    episodes: list[Episode] = []
    obs_keys: list[str] | None = None
    for index, ep in enumerate(dataset.iterate_episodes()):
        if index == 0 and isinstance(ep.observations, dict):
            obs_keys = flatten_dict_keys(ep.observations)
        observations = flatten_observations(ep.observations, obs_keys)
        actions = np.asarray(ep.actions, dtype=np.float32).reshape(len(ep.actions), -1)
        # A Minari episode holds the reset observation too: N+1 observations for N actions.
        if len(observations) == len(actions) + 1:
            observations = observations[:-1]
        episodes.append(
            _checked_episode(
                observations,
                actions,
                np.asarray(ep.rewards, dtype=np.float64),
                bool(np.asarray(ep.terminations)[-1]) if len(ep.terminations) else False,
                f"{source} episode {index}",
            )
        )
    if not episodes:
        raise DatasetError(f"dataset {source!r} holds no episodes")

    env_spec = dataset.spec.env_spec
    metadata = dataset.storage.metadata
    low, high = _box_bounds(dataset.action_space)
    ref_min = metadata.get("ref_min_score")
    ref_max = metadata.get("ref_max_score")
    if ref_min is None or ref_max is None:
        ref_min, ref_max = _known_reference(str(metadata.get("dataset_id", source)))
    return OfflineDataset(
        episodes=episodes,
        source=source,
        dataset_id=str(metadata.get("dataset_id", source)),
        env_id=env_spec.id if env_spec is not None else None,
        env_kwargs=dict(env_spec.kwargs) if env_spec is not None else {},
        max_episode_steps=env_spec.max_episode_steps if env_spec is not None else None,
        obs_keys=obs_keys,
        action_low=low,
        action_high=high,
        ref_min_score=None if ref_min is None else float(ref_min),
        ref_max_score=None if ref_max is None else float(ref_max),
    )


def _box_bounds(space: Any) -> tuple[list[float] | None, list[float] | None]:
    low = getattr(space, "low", None)
    high = getattr(space, "high", None)
    if low is None or high is None or not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        return None, None
    return np.asarray(low, dtype=np.float64).ravel().tolist(), np.asarray(
        high, dtype=np.float64
    ).ravel().tolist()


def _known_reference(dataset_id: str) -> tuple[float | None, float | None]:
    name = dataset_id.lower()
    for key in sorted(REFERENCE_SCORES, key=len, reverse=True):
        if key in name:
            return REFERENCE_SCORES[key]
    return None, None


# ----------------------------------------------------------------------------------------------- HDF5
def load_d4rl_hdf5(path: Path) -> OfflineDataset:
    """A D4RL-style file: flat arrays `observations`, `actions`, `rewards`, `terminals`, `timeouts`; episodes end
    where a terminal or a timeout is set (the last one ends wherever the arrays end)."""
    try:
        handle = h5py.File(path, "r")
    except OSError as exc:
        raise DatasetError(f"{path} is not a readable HDF5 file ({exc}); is it truncated?") from None
    with handle:
        missing = [k for k in D4RL_KEYS if k not in handle]
        if missing:
            raise DatasetError(
                f"{path} lacks the D4RL key(s) {', '.join(missing)}; it has {', '.join(sorted(handle.keys()))}"
            )
        try:
            arrays = {k: np.asarray(handle[k]) for k in D4RL_KEYS}
        except (OSError, TypeError) as exc:
            raise DatasetError(f"could not read {path} ({exc}); is it truncated?") from None
        env_id = handle.attrs.get("env_id")
        max_steps = handle.attrs.get("max_episode_steps")

    lengths = {k: len(v) for k, v in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise DatasetError(f"{path} has mismatched lengths: {lengths}")
    if lengths["observations"] == 0:
        raise DatasetError(f"{path} holds no transitions")
    ends = np.flatnonzero(arrays["terminals"].astype(bool) | arrays["timeouts"].astype(bool))
    bounds = list(ends + 1)
    if not bounds or bounds[-1] != lengths["observations"]:
        bounds.append(lengths["observations"])
    episodes: list[Episode] = []
    start = 0
    for index, stop in enumerate(bounds):
        obs = arrays["observations"][start:stop].astype(np.float32).reshape(stop - start, -1)
        act = arrays["actions"][start:stop].astype(np.float32).reshape(stop - start, -1)
        rew = arrays["rewards"][start:stop].astype(np.float64).ravel()
        episodes.append(
            _checked_episode(obs, act, rew, bool(arrays["terminals"][stop - 1]), f"{path} episode {index}")
        )
        start = stop
    ref_min, ref_max = _known_reference(path.stem)
    return OfflineDataset(
        episodes=episodes,
        source=str(path),
        dataset_id=path.stem,
        env_id=env_id.decode()
        if isinstance(env_id, bytes)
        else (str(env_id) if env_id is not None else None),
        max_episode_steps=int(max_steps) if max_steps is not None else None,
        ref_min_score=ref_min,
        ref_max_score=ref_max,
    )


def _checked_episode(
    obs: np.ndarray, act: np.ndarray, rew: np.ndarray, terminated: bool, where: str
) -> Episode:
    try:
        episode = Episode(obs, act, rew, terminated)
    except ValueError as exc:
        raise DatasetError(f"{where}: {exc}") from None
    for name, arr in (("observations", obs), ("actions", act), ("rewards", rew)):
        if not np.all(np.isfinite(arr)):
            bad = int(np.argwhere(~np.isfinite(arr.reshape(len(arr), -1)))[0][0])
            raise DatasetError(f"{where}: {name} hold NaN or Inf (first at step {bad}); clean the data first")
    return episode


def summarize(dataset: OfflineDataset) -> dict[str, Any]:
    """Size, dimensions, return spread and reference scores of a dataset, for logs and result files."""
    returns = np.array([e.total_reward for e in dataset.episodes])
    return {
        "dataset": dataset.dataset_id,
        "episodes": len(dataset.episodes),
        "transitions": dataset.num_transitions,
        "obs_dim": dataset.obs_dim,
        "act_dim": dataset.act_dim,
        "return_mean": float(returns.mean()),
        "return_min": float(returns.min()),
        "return_max": float(returns.max()),
        "ref_min_score": dataset.ref_min_score,
        "ref_max_score": dataset.ref_max_score,
    }
