"""The robotic protocol's data: the check of the scripted kitchen controller, the PointMaze and kitchen datasets
(made once per spec and data version under WORK/data), and what the page says about each dataset."""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from trainer.data.loaders import load_offline_dataset, summarize
from trainer.datagen.kitchen import DEFAULT_NOISE, generate_kitchen
from trainer.datagen.pointmaze import generate_pointmaze
from trainer.experiments.kitchen_learnability import controller_check
from trainer.experiments.robotic.configuration import DATA_VERSION, DatasetSpec, NotCached


def check_kitchen_controller(episodes: int = 50, *, progress: bool = True) -> dict[str, Any]:
    """The scripted controller with the data's action noise from `episodes` seeded (reset-noise) starts (seeds
    0 ..): how often it completes all four tasks within the env's 280-step limit, per-task rates and steps
    (`trainer.experiments.kitchen_learnability.controller_check`)."""
    return controller_check(episodes, seed=0, noise=DEFAULT_NOISE, progress=progress)


# ---------------------------------------------------------------------------------------------- datasets
# Bump when the scripted kitchen controller or its check changes, so the check runs again (3: the Markov
# controller, checked with the data's action noise).
CONTROLLER_VERSION = 3


def generate(
    spec: DatasetSpec, root: Path, *, progress: bool = True, cached_only: bool = False
) -> tuple[Path, float]:
    """Generate one dataset under root/<name> (or reuse the one there made from the same spec); returns (path,
    CPU seconds it took to make)."""
    folder = root / spec.name
    stamp = folder / "spec.json"
    wanted = {**asdict(spec), "data_version": DATA_VERSION[spec.kind]}
    if stamp.is_file():
        made = json.loads(stamp.read_text())
        if made.get("spec") == wanted:
            return Path(made["path"]), float(made["cpu_seconds"])
    if cached_only:
        raise NotCached(f"{spec.name} data")
    started = time.process_time()
    out = str(folder / "dataset")
    if spec.kind == "kitchen":
        path = generate_kitchen(out, variant=spec.variant, episodes=spec.episodes, progress=progress)
    elif spec.kind == "pointmaze":
        path = generate_pointmaze(
            out, maze=spec.maze, variant=spec.variant, episodes=spec.episodes, progress=progress
        )
    else:
        raise ValueError(f"dataset kind must be 'kitchen' or 'pointmaze', got {spec.kind!r}")
    cpu = time.process_time() - started
    stamp.write_text(json.dumps({"spec": wanted, "path": str(path), "cpu_seconds": cpu}, indent=2) + "\n")
    return path, cpu


def dataset_stats(path: Path) -> dict[str, Any]:
    """What the page says about a dataset: size, return spread and (kitchen) how many episodes hold k tasks."""
    data = load_offline_dataset(str(path))
    summary = summarize(data)
    summary.pop("dataset")
    returns = np.array([e.total_reward for e in data.episodes])
    lengths = np.array([len(e) for e in data.episodes])
    summary.update(
        {
            "mean_length": float(lengths.mean()),
            "terminated": int(sum(e.terminated for e in data.episodes)),
            "env_id": data.env_id,
            "reset_noise": data.env_kwargs.get("reset_noise"),
        }
    )
    if data.env_id and "Kitchen" in data.env_id:
        summary["episodes_by_tasks"] = {str(k): int((returns == k).sum()) for k in range(5)}
    return summary
