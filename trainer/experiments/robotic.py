"""The robotic results: PointMaze and FrankaKitchen datasets made here, IRvS against IBC, BC and RvS (eta_inv = 10).

`trainer reproduce robotic` (1) checks the scripted kitchen controller noise-free over seeded episodes, (2)
generates the datasets, (3) trains every algorithm on every dataset for every seed (one torch thread each, one at
a time), (4) evaluates each run over seeded episodes and (5) rewrites docs/results/robotic.md with the config and
the CPU time (process time of this single-threaded process) of every run.

The configuration is sized for a shared 2-core CPU; the paper-size configuration (`--preset paper` of
`trainer fit`: a 512x8 energy net, 100 Langevin steps, batch 512, 100k steps) is documented, not run here.
"""

from __future__ import annotations

import json
import logging
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from service.protocol.sampler import SamplerSpec
from trainer.config import (
    DEFAULT_ETA_INV,
    DataConfig,
    EBMConfig,
    NetworkConfig,
    OptimConfig,
    RvSConfig,
    TrainConfig,
)

log = logging.getLogger(__name__)


@dataclass
class DatasetSpec:
    # Short name used in the tables and folder names.
    name: str
    # "kitchen" or "pointmaze".
    kind: str
    # Variant (kitchen: complete/partial/mixed; pointmaze: expert/noisy/mixed).
    variant: str
    # Episodes to generate.
    episodes: int
    # PointMaze layout (umaze/medium); ignored for the kitchen.
    maze: str = "umaze"


@dataclass
class RoboticConfig:
    datasets: list[DatasetSpec] = field(
        default_factory=lambda: [
            DatasetSpec("pointmaze-umaze-mixed", "pointmaze", "mixed", 300),
            DatasetSpec("kitchen-complete", "kitchen", "complete", 60),
            DatasetSpec("kitchen-partial", "kitchen", "partial", 60),
            DatasetSpec("kitchen-mixed", "kitchen", "mixed", 60),
        ]
    )
    algos: tuple[str, ...] = ("irvs", "ibc", "bc", "rvs")
    seeds: tuple[int, ...] = (0, 1, 2)
    # Evaluation episodes per run (seeds 100_000 + run seed * 1000 + i).
    eval_episodes: int = 20
    # Noise-free controller-check episodes (seeds 0 .. n-1).
    controller_episodes: int = 50
    # Shared training settings of every run (algo, dataset and seed are filled in per run).
    train: TrainConfig = field(
        default_factory=lambda: TrainConfig(
            data=DataConfig(return_definition="average"),
            # 128x2 with 10-step counter-examples: about 0.025 CPU s a step for the energy models here
            # (256x2 with 20 steps took 0.4 s), so a cell of 3 seeds fits in a few CPU minutes.
            network=NetworkConfig(width=128, depth=2),
            optim=OptimConfig(batch_size=128, steps=1000),
            ebm=EBMConfig(num_counter_examples=8, train_sampler=SamplerSpec(steps=10)),
            rvs=RvSConfig(width=256, depth=2),
            inference=SamplerSpec(steps=20, num_samples=32),
            log_every=50,
            checkpoint_every=1000,
            threads=1,
        )
    )


# ------------------------------------------------------------------------------------------- controller
def check_kitchen_controller(episodes: int = 50, *, progress: bool = True) -> dict[str, Any]:
    """Run the scripted controller noise-free on `episodes` seeded resets; report how often it completes all
    four tasks within the env's 280-step limit, per-task rates and steps."""
    from tqdm import tqdm

    from trainer.datagen.kitchen import COMPLETE_ORDER, make_kitchen_env, run_episode

    env = make_kitchen_env()
    rng = np.random.default_rng(0)
    started = time.process_time()
    rows = []
    for seed in tqdm(range(episodes), desc="kitchen controller", disable=not progress):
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
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import BONUS_THRESH, OBS_ELEMENT_GOALS

    achieved = np.asarray(record.observations["achieved_goal"][task])[1:]
    hits = np.flatnonzero(np.linalg.norm(achieved - OBS_ELEMENT_GOALS[task], axis=1) < BONUS_THRESH)
    return int(hits[0]) + 1 if len(hits) else None


# ---------------------------------------------------------------------------------------------- datasets
def generate(spec: DatasetSpec, root: Path, *, progress: bool = True) -> tuple[Path, float]:
    """Generate one dataset under root/<name>; returns (path, CPU seconds)."""
    from trainer.datagen.kitchen import generate_kitchen
    from trainer.datagen.pointmaze import generate_pointmaze

    started = time.process_time()
    out = str(root / spec.name)
    if spec.kind == "kitchen":
        path = generate_kitchen(out, variant=spec.variant, episodes=spec.episodes, progress=progress)
    elif spec.kind == "pointmaze":
        path = generate_pointmaze(
            out, maze=spec.maze, variant=spec.variant, episodes=spec.episodes, progress=progress
        )
    else:
        raise ValueError(f"dataset kind must be 'kitchen' or 'pointmaze', got {spec.kind!r}")
    return path, time.process_time() - started


def dataset_summary(path: Path) -> dict[str, Any]:
    from trainer.data.loaders import load_offline_dataset, summarize

    summary = summarize(load_offline_dataset(str(path)))
    summary.pop("dataset")
    return summary


# ------------------------------------------------------------------------------------------------- runs
def train_and_eval(
    config: RoboticConfig, dataset: Path, algo: str, seed: int, run_dir: Path, *, progress: bool = True
) -> dict[str, Any]:
    from trainer.config import merge
    from trainer.evaluate import evaluate
    from trainer.fit import fit
    from trainer.run import load_policy

    overrides: dict[str, Any] = {"algo": algo, "dataset": str(dataset), "seed": seed}
    if algo in DEFAULT_ETA_INV:
        overrides["inference"] = {"eta_inv": DEFAULT_ETA_INV[algo]}
    train = merge(config.train, overrides)
    torch.set_num_threads(1)
    started = time.process_time()
    fit(train, run_dir, progress=progress)
    fit_cpu = time.process_time() - started
    policy = load_policy(run_dir)
    started = time.process_time()
    report = evaluate(
        policy,
        episodes=config.eval_episodes,
        seed=100_000 + seed * 1000,
        parallel=config.eval_episodes,
        progress=progress,
    )
    eval_cpu = time.process_time() - started
    returns = np.array([r.total_return for r in report.results])
    return {
        "algo": algo,
        "seed": seed,
        "mean_return": report.mean_return,
        "normalized_score": report.normalized_score,
        "success_rate": report.success_rate,
        "all_returns": returns.tolist(),
        "fit_cpu_seconds": fit_cpu,
        "eval_cpu_seconds": eval_cpu,
        "eta_inv": report.settings["eta_inv"],
    }


def run_robotic(
    work: Path,
    config: RoboticConfig,
    *,
    progress: bool = True,
    skip_controller: bool = False,
    command: str = "trainer reproduce robotic",
) -> dict[str, Any]:
    work.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {
        "command": command,
        "config": {
            "datasets": [asdict(d) for d in config.datasets],
            "algos": list(config.algos),
            "seeds": list(config.seeds),
            "eval_episodes": config.eval_episodes,
            "train": config.train.to_dict(),
        },
        "machine": f"{platform.processor() or platform.machine()}, torch threads 1",
        "datasets": {},
        "runs": {},
    }
    if not skip_controller:
        results["controller"] = check_kitchen_controller(config.controller_episodes, progress=progress)
        log.info("controller: %s", results["controller"])
    for spec in config.datasets:
        path, cpu = generate(spec, work / "data", progress=progress)
        results["datasets"][spec.name] = {**asdict(spec), "path": str(path), "cpu_seconds": cpu}
        results["datasets"][spec.name].update(dataset_summary(path))
        for algo in config.algos:
            for seed in config.seeds:
                key = f"{spec.name}/{algo}/{seed}"
                row = train_and_eval(
                    config, path, algo, seed, work / "runs" / spec.name / algo / str(seed), progress=progress
                )
                results["runs"][key] = {"dataset": spec.name, **row}
                log.info("%s: return %.3f (fit %.0f s CPU)", key, row["mean_return"], row["fit_cpu_seconds"])
                (work / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    (work / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    return results


# -------------------------------------------------------------------------------------------------- doc
def _table(results: dict[str, Any]) -> list[str]:
    lines = [
        "| dataset | algorithm | mean return (± std over seeds) | tasks completed (kitchen, 0-4) | "
        "normalised score | fit CPU s / run | eval CPU s / run |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    datasets = list(results["datasets"])
    algos = results["config"]["algos"]
    for name in datasets:
        for algo in algos:
            rows = [r for r in results["runs"].values() if r["dataset"] == name and r["algo"] == algo]
            if not rows:
                continue
            means = np.array([r["mean_return"] for r in rows])
            scores = [r["normalized_score"] for r in rows if r["normalized_score"] is not None]
            tasks = f"{means.mean():.2f}" if name.startswith("kitchen") else "-"
            score = f"{np.mean(scores):.1f}" if scores else "-"
            lines.append(
                f"| {name} | {algo} | {means.mean():.2f} ± {means.std():.2f} (n={len(rows)}) | {tasks} | "
                f"{score} | {np.mean([r['fit_cpu_seconds'] for r in rows]):.0f} | "
                f"{np.mean([r['eval_cpu_seconds'] for r in rows]):.0f} |"
            )
    return lines


def _best_lines(results: dict[str, Any]) -> list[str]:
    """One line per dataset naming the algorithm with the highest mean return over seeds."""
    out, irvs_best = [], []
    for name in results["datasets"]:
        means = {}
        for algo in results["config"]["algos"]:
            rows = [
                r["mean_return"]
                for r in results["runs"].values()
                if r["dataset"] == name and r["algo"] == algo
            ]
            if rows:
                means[algo] = float(np.mean(rows))
        if means:
            best = max(means, key=lambda a: means[a])
            ranked = ", ".join(f"{a} {means[a]:.2f}" for a in sorted(means, key=lambda a: -means[a]))
            out.append(f"- {name}: best {best} ({ranked})")
            if best == "irvs":
                irvs_best.append(name)
    verdict = (
        f"IRvS is best on {', '.join(irvs_best)}"
        if irvs_best
        else "IRvS is best on none of them at this size, unlike in the paper's full-size runs"
    )
    return [f"Ranking by mean return over seeds ({verdict}):", "", *out]


def best_kitchen_run(results: dict[str, Any]) -> str | None:
    """The key (dataset/algo/seed) of the kitchen run with the highest mean return (ties: the first listed)."""
    kitchen = {k: r for k, r in results["runs"].items() if r["dataset"].startswith("kitchen")}
    if not kitchen:
        return None
    return max(kitchen, key=lambda k: kitchen[k]["mean_return"])


def write_doc(results: dict[str, Any], path: Path, *, command: str) -> Path:
    train = results["config"]["train"]
    lines = [
        "# Robotic results: PointMaze and FrankaKitchen datasets made here",
        "",
        f"Regenerate with `{command}` (raw results: `runs/robotic/results.json`). Machine: "
        f"{results['machine']}.",
        "Every number below comes from that command's run; CPU seconds are process time of the single-threaded",
        "run (the box's 2 cores were shared with other work, so wall time was longer).",
        "",
    ]
    if "controller" in results:
        c = results["controller"]
        per_task = ", ".join(f"{k} {v:.0%}" for k, v in c["per_task_rate"].items())
        lines += [
            "## Scripted kitchen controller (noise-free)",
            "",
            f"{c['episodes']} seeded episodes (seeds 0-{c['episodes'] - 1}, `FrankaKitchen-v1` with the four "
            "target tasks, 280-step limit): ",
            f"all four tasks completed in **{c['all_four_rate']:.0%}** of episodes; mean tasks "
            f"{c['mean_tasks']:.2f}; per task: {per_task}; mean episode length {c['mean_steps']:.0f} steps "
            f"(longest {c['max_steps']}); {c['cpu_seconds']:.0f} CPU s in all.",
            "",
        ]
    lines += [
        "## Datasets",
        "",
        "| dataset | episodes | transitions | obs / act dims | return mean [min, max] | reference min / max | "
        "CPU s to make |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, d in results["datasets"].items():
        lines.append(
            f"| {name} | {d['episodes']} | {d['transitions']} | {d['obs_dim']} / {d['act_dim']} | "
            f"{d['return_mean']:.2f} [{d['return_min']:.0f}, {d['return_max']:.0f}] | "
            f"{d['ref_min_score']:.2f} / {d['ref_max_score']:.2f} | {d['cpu_seconds']:.0f} |"
        )
    lines += [
        "",
        "## Policies",
        "",
        f"{len(results['config']['seeds'])} training seeds × {results['config']['eval_episodes']} evaluation "
        "episodes per cell. Normalised score = 100·(R − min)/(max − min) with the dataset's reference scores "
        "(kitchen: 0 / 4, so the kitchen score is 25 × tasks completed).",
        "",
        *_table(results),
        "",
        *_best_lines(results),
        "",
        "Configuration of every run (the CPU size; `--preset paper` of `trainer fit` is the paper's):",
        "",
        f"- network {train['network']['width']}×{train['network']['depth']} (spectral norm "
        f"{train['network']['spectral_norm']}), batch {train['optim']['batch_size']}, "
        f"{train['optim']['steps']} steps, Adam lr {train['optim']['lr']}, one torch thread",
        f"- energy models: {train['ebm']['num_counter_examples']} counter-examples from "
        f"{train['ebm']['train_sampler']['steps']}-step Langevin; inference "
        f"{train['inference']['num_samples']} chains × {train['inference']['steps']} steps, "
        f"eta_inv {train['inference']['eta_inv']} (IRvS), RvS eta_inv = 10",
        f"- RvS: {train['rvs']['num_atoms']}-atom p(G|s), {train['rvs']['width']}×{train['rvs']['depth']} MLPs; "
        f"returns: {train['data']['return_definition']}",
        "",
    ]
    best = best_kitchen_run(results)
    if best is not None:
        row = results["runs"][best]
        lines += [
            "## kitchen.onnx",
            "",
            f"The best kitchen run above is `{best}` (mean return {row['mean_return']:.2f} tasks over "
            f"{results['config']['eval_episodes']} episodes; picked on those same episodes, so the figure is "
            "optimistic). It is exported, served and driven with:",
            "",
            "```bash",
            f"trainer export runs/robotic/runs/{best} -o models/kitchen.onnx --check",
            "irvs-service --model models/kitchen.onnx --port 8000 &",
            "irvs-sim --server http://127.0.0.1:8000 --episodes 5   # FrankaKitchen-v1, tasks from the card",
            "```",
            "",
        ]
    lines += [
        "## What the datasets are",
        "",
        "- PointMaze (`trainer datagen pointmaze`): a BFS waypoint planner over the maze cells and a PD "
        "controller a = 10·(waypoint − position) − velocity, Gaussian action noise, clipped to the box. "
        "`mixed` is a third expert (σ 0.1), a third noisy (σ 0.5), a third goal-agnostic wandering to random "
        "cells. Sparse reward, so the return counts steps at the goal; σ 0.5 barely slows the PD controller, so "
        "the spread of returns comes from the wandering third. Reference scores: the mean return of a "
        "uniform random policy (min) and of the noise-free planner (max) on 20 episodes each.",
        "- FrankaKitchen (`trainer datagen kitchen`): the scripted damped-least-squares IK controller above "
        "with action noise σ 0.05. `complete`: microwave, kettle, light switch, slide cabinet in order; "
        "`partial`: half the episodes all four in order, the rest one to three of them then goal-agnostic "
        "reaching; `mixed`: one to three in random orders, never all four. Only the four target tasks are "
        "scripted (D4RL's partial/mixed also touch other objects; here that role is played by reaching "
        "motions). At σ 0.1 the script mostly finishes three of the four in the 280-step limit, so the "
        "default is 0.05.",
        "",
        "## Paper-size configuration (documented, not run here)",
        "",
        "`trainer fit --preset paper` gives the appendix's 512×8 energy net, 100-step Langevin, batch 512 and "
        "100k steps. By FLOP count one such IRvS step is about 2,500× a step of the configuration above "
        "(width² × depth 64×, counter-example Langevin steps 10×, batch 4×), and it runs 100× as many steps, "
        "so the paper-size numbers are not reproduced here; the numbers above are for the CPU size only.",
        "",
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path
