"""The robotic protocol's data: the check of the scripted kitchen controller, the PointMaze and kitchen datasets
(made once per spec and data version under WORK/data), and what the page says about each dataset."""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium_robotics.envs.franka_kitchen.kitchen_env import BONUS_THRESH, OBS_ELEMENT_GOALS

from clients.console import progress as progress_bar
from trainer.data.loaders import load_offline_dataset, summarize
from trainer.datagen.kitchen import COMPLETE_ORDER, generate_kitchen, make_kitchen_env, run_episode
from trainer.datagen.pointmaze import generate_pointmaze
from trainer.experiments.robotic.configuration import DatasetSpec, NotCached


def check_kitchen_controller(episodes: int = 50, *, progress: bool = True) -> dict[str, Any]:
    """Run the scripted controller without action noise from `episodes` seeded (reset-noise) starts; report how
    often it completes all four tasks within the env's 280-step limit, per-task rates and steps."""
    env = make_kitchen_env()
    rng = np.random.default_rng(0)
    started = time.process_time()
    rows = []
    for seed in progress_bar(range(episodes), desc="kitchen controller", disable=not progress):
        record = run_episode(env, list(COMPLETE_ORDER), seed, rng, noise=0.0)
        done_at = {}
        for task in COMPLETE_ORDER:
            goal_hits = _task_completion_step(record, task)
            if goal_hits is not None:
                done_at[task] = goal_hits
        rows.append(
            {"seed": seed, "tasks": float(record.rewards.sum()), "steps": len(record.actions), **done_at}
        )
    env.close()
    tasks = np.array([r["tasks"] for r in rows])
    return {
        "episodes": episodes,
        "all_four_rate": float(np.mean(tasks == 4)),
        "mean_tasks": float(tasks.mean()),
        "per_task_rate": {t: float(np.mean([t in r for r in rows])) for t in COMPLETE_ORDER},
        "mean_steps": float(np.mean([r["steps"] for r in rows])),
        "max_steps": int(np.max([r["steps"] for r in rows])),
        "cpu_seconds": time.process_time() - started,
    }


def _task_completion_step(record: Any, task: str) -> int | None:
    achieved = np.asarray(record.observations["achieved_goal"][task])[1:]
    hits = np.flatnonzero(np.linalg.norm(achieved - OBS_ELEMENT_GOALS[task], axis=1) < BONUS_THRESH)
    return int(hits[0]) + 1 if len(hits) else None


# ---------------------------------------------------------------------------------------------- datasets
# Per kind of dataset: bump when a generator changes what it writes, so cached datasets of that kind are made
# again (kitchen 3: partial and mixed replace target tasks by other objects).
DATA_VERSION = {"pointmaze": 2, "kitchen": 3}
# Bump when the scripted kitchen controller's target tasks change, so its check runs again.
CONTROLLER_VERSION = 2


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
