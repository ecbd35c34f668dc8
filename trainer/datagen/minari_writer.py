"""Write episodes as a Minari dataset with `minari.create_dataset_from_buffers` (which needs no jax, unlike
DataCollector), either into the local Minari store by id or into a folder of its own."""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
from minari.data_collector import EpisodeBuffer

from clients.envs import make_env


@dataclass
class EpisodeRecord:
    """One generated episode: N+1 observations (the reset one included), N of everything else."""

    observations: Any  # np.ndarray [N+1, ...] or a dict of them
    actions: np.ndarray
    rewards: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    seed: int | None = None
    infos: dict[str, Any] = field(default_factory=dict)


def is_folder_target(out: str) -> bool:
    """`--out` names a folder when it looks like a path (starts with '.', '/' or '~') or has no '-vN' version
    suffix; otherwise (namespace/env/name-vN) it is a Minari id for the local store."""
    if out.startswith((".", "/", "~")):
        return True
    last = out.rstrip("/").split("/")[-1]
    return not ("-v" in last and last.rsplit("-v", 1)[1].isdigit())


@contextmanager
def _store_root(root: Path | None) -> Iterator[None]:
    previous = os.environ.get("MINARI_DATASETS_PATH")
    if root is not None:
        os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if root is not None:
            if previous is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = previous


def write_minari_dataset(
    out: str,
    default_id: str,
    records: list[EpisodeRecord],
    *,
    env_id: str,
    env_kwargs: dict[str, Any] | None = None,
    algorithm_name: str,
    description: str,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    overwrite: bool = True,
) -> Path:
    """Write `records`; `out` is a folder (the dataset lands in it, under `default_id`) or a Minari id.
    Returns the dataset's folder (the one holding data/)."""
    if not records:
        raise ValueError("no episodes to write")
    folder = is_folder_target(out)
    root = Path(out).expanduser().resolve() if folder else None
    dataset_id = default_id if folder else out
    if root is not None:
        root.mkdir(parents=True, exist_ok=True)
    with _store_root(root):
        target = minari.storage.get_dataset_path(dataset_id)
        if target.exists():
            if not overwrite:
                raise FileExistsError(f"dataset {dataset_id} already exists at {target}")
            shutil.rmtree(target)
        env = make_env(env_id, **(env_kwargs or {}))
        buffers = [
            EpisodeBuffer(
                id=i,
                seed=r.seed,
                observations=r.observations,
                actions=np.asarray(r.actions),
                rewards=list(np.asarray(r.rewards, dtype=np.float64)),
                terminations=list(np.asarray(r.terminations, dtype=bool)),
                truncations=list(np.asarray(r.truncations, dtype=bool)),
                infos=r.infos or None,
            )
            for i, r in enumerate(records)
        ]
        spec = env.spec if env.spec is not None else gym.spec(env_id)
        minari.create_dataset_from_buffers(
            dataset_id=dataset_id,
            buffer=buffers,
            env=spec,
            algorithm_name=algorithm_name,
            author="irvs",
            author_email="irvs@localhost",
            code_permalink="irvs trainer datagen",
            eval_env=spec,
            description=description,
            ref_min_score=ref_min_score,
            ref_max_score=ref_max_score,
        )
        env.close()
        return Path(target)
