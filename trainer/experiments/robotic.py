"""The robotic results: PointMaze and FrankaKitchen datasets made here; IRvS against IBC, BC, RvS and d3rlpy's
IQL, TD3+BC and CQL at an equal CPU budget.

`trainer reproduce robotic` (1) checks the scripted kitchen controller over seeded (initial-state noise, no
action noise) episodes, (2) generates the datasets, (3) for every dataset: trains every method on a separate
selection seed and picks eta_inv (IRvS, RvS) on separate selection episodes, then trains every method on each test
seed for the same CPU seconds (process time, one torch thread), saving it at fractions of the budget, and
evaluates the final model on the test episodes and the earlier ones on fewer (the learning curve), (4) writes
docs/results/robotic.md, docs/results/robotic/results.json (one row per dataset, method and seed) and one
learning-curve PNG per dataset.

Every fit and every evaluation is cached under WORK (keyed by what it depends on), so a stopped run resumes
where it was and `--doc-only` rewrites the page from the results JSON without training.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import time
import uuid
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from service.protocol.sampler import SamplerSpec
from trainer.config import (
    DataConfig,
    EBMConfig,
    NetworkConfig,
    OptimConfig,
    RvSConfig,
    TrainConfig,
    without_placement,
)
from trainer.experiments.core import Task, run_graph

log = logging.getLogger(__name__)

PROJECT_ALGOS = ("irvs", "ibc", "bc", "rvs")
D3RLPY_ALGOS = ("iql", "td3bc", "cql")
LABELS = {
    "irvs": "IRvS",
    "ibc": "IBC",
    "bc": "BC",
    "rvs": "RvS",
    "iql": "IQL (d3rlpy)",
    "td3bc": "TD3+BC (d3rlpy)",
    "cql": "CQL (d3rlpy)",
}
# Environment seeds: test episodes of training seed s are TEST_SEED_BASE + 1000 s + i; selection episodes are
# SELECTION_SEED_BASE + i; the two ranges never meet (and neither meets the data's seeds, 0 .. episodes).
TEST_SEED_BASE = 100_000
SELECTION_SEED_BASE = 900_000
# How eta_inv can be picked from its selection returns (`RoboticConfig.selection_rule`, `pick_eta`).
SELECTION_RULES = ("best", "one_se")


def _check_selection_rule(rule: str) -> None:
    if rule not in SELECTION_RULES:
        raise ValueError(f"selection_rule must be one of {', '.join(SELECTION_RULES)}, got {rule!r}")


class NotCached(LookupError):
    """A fit or an evaluation that a cached-only run would have to compute."""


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
            DatasetSpec("pointmaze-medium-mixed", "pointmaze", "mixed", 300, maze="medium"),
            # D4RL's kitchen-partial and kitchen-mixed hold about 600 demonstrations each.
            DatasetSpec("kitchen-partial", "kitchen", "partial", 600),
            DatasetSpec("kitchen-mixed", "kitchen", "mixed", 600),
        ]
    )
    algos: tuple[str, ...] = PROJECT_ALGOS + D3RLPY_ALGOS
    # Training seeds whose models are tested.
    seeds: tuple[int, ...] = (0, 1, 2)
    # The training seed of the selection runs (never tested).
    selection_seed: int = 100
    # Training budget of every run: CPU seconds of process time on one torch thread (data loading excluded).
    cpu_seconds: float = 120.0
    # Fractions of the budget at which a model is also saved and scored (the learning curve).
    curve_fractions: tuple[float, ...] = (0.25, 0.5)
    # Test episodes per training seed (final models) and per curve point. The curve's earlier points take 5
    # episodes (15 over the 3 seeds): at 10 they cost 9% of the whole run's CPU time, and they back no claim.
    test_episodes: int = 50
    curve_episodes: int = 5
    # Selection episodes per candidate setting.
    selection_episodes: int = 20
    # eta_inv candidates per return-conditioned method, picked on the selection seed and episodes; each grid is
    # listed from the least tilt up (`selection_rule` reads that order).
    eta_grid: dict[str, tuple[float, ...]] = field(
        default_factory=lambda: {"irvs": (0.0, 1.0, 3.0, 10.0), "rvs": (1.0, 10.0, 100.0)}
    )
    # How eta_inv is picked from the selection returns: "best" (the highest mean return) or "one_se" (the least
    # tilt whose mean is within one standard error, over the selection episodes, of the highest). A 20-episode
    # mean of kitchen tasks has an SE of about 0.1 task, as large as the differences between tilts (kitchen-mixed's
    # selection seed in the first complete run: 0.45 / 0.35 / 0.20 / 0.55 tasks at eta_inv 0 / 1 / 3 / 10, each
    # ± 0.09-0.11), so "best" picks noise there; "one_se" takes more tilt only where the selection episodes show
    # it pays.
    selection_rule: str = "one_se"
    # Seeded controller-check episodes (seeds 0 .. n-1).
    controller_episodes: int = 50
    # d3rlpy batch size (its default).
    d3rlpy_batch_size: int = 256
    # Runs trained and scored at once, one process each (every run has its own CPU-second budget on one thread,
    # so this changes the wall time only).
    jobs: int = 1
    # Train and roll out nothing: report only the cells whose fits and evaluations are already cached (the page
    # lists the missing ones).
    cached_only: bool = False
    # Shared settings of the project's methods (algo, dataset and seed are filled in per run; optim.steps is
    # only a cap: the CPU budget ends a run).
    train: TrainConfig = field(
        default_factory=lambda: TrainConfig(
            data=DataConfig(return_definition="average"),
            network=NetworkConfig(width=128, depth=2),
            optim=OptimConfig(batch_size=128, steps=10_000_000),
            ebm=EBMConfig(num_counter_examples=8, train_sampler=SamplerSpec(steps=10)),
            rvs=RvSConfig(width=256, depth=2),
            inference=SamplerSpec(steps=20, num_samples=32),
            log_every=50,
            checkpoint_every=10_000_000,
            threads=1,
            # The budget is CPU seconds on one thread: a GPU would make the comparison meaningless.
            device="cpu",
        )
    )

    # Per-method overrides of `train` (nested dicts, as `trainer.config.merge` takes them): settings one method
    # was measured to need (docs/results/robotic.md, ablation), which the other methods keep at `train`'s.
    method_train: dict[str, dict[str, Any]] = field(
        default_factory=lambda: {
            # The return-conditioned methods scale G between its 2nd and 98th percentiles: on the kitchen data the
            # average return-to-go peaks where a task completes near an episode's end (up to 1.0 against a typical
            # 0.004-0.014), so min-max scaling put 99.8% of G within 0.1 of -1 and every counter-example with
            # another G was told apart by G alone. On PointMaze both scalings give the same G.
            algo: {"data": {"return_scaling": "percentile"}}
            for algo in ("irvs", "rvs")
        }
    )

    # Per-method inference settings (SamplerSpec fields) over the run's own `train.inference`, at every
    # evaluation (selection and test) and in the exported kitchen card. Inference does not change a fit, so these
    # leave the cached runs alone. IRvS draws the paper's 64 chains: its argmin of E - eta_inv * G ranks chains
    # over (a, G), and on kitchen-mixed (3 selection-only training seeds x 20 selection episodes, eta_inv 3) 64
    # chains scored 0.42 tasks per episode (0.47 with 50 steps) against 0.35 with 32; 50 steps with 32 chains
    # scored 0.37. IBC with 64 chains x 50 steps scored as with 32 x 20 (0.32 both), so it keeps the shared ones.
    method_inference: dict[str, dict[str, Any]] = field(default_factory=lambda: {"irvs": {"num_samples": 64}})

    # Per-dataset-kind overrides ("kitchen", "pointmaze") of a method's settings, over `method_train`: a setting
    # one method was measured to need on one kind of task, e.g. how G is defined where the reward is a count of
    # tasks done. Empty: every dataset trains a method the same way.
    kind_train: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_selection_rule(self.selection_rule)

    def inference_for(self, algo: str) -> dict[str, Any] | None:
        """The method's inference overrides for `evaluate_cached` (None: the run's own settings)."""
        return dict(self.method_inference.get(algo, {})) or None

    def shared_config(self, algo: str, dataset: Path, seed: int) -> TrainConfig:
        """`train` for one run, without the method's own overrides."""
        from trainer.config import merge

        return merge(self.train, {"algo": algo, "dataset": str(dataset), "seed": seed})

    def train_config(self, algo: str, dataset: Path, seed: int, kind: str | None = None) -> TrainConfig:
        """One run's settings: `train`, the method's own (`method_train`), then those of the dataset's `kind`."""
        from trainer.config import merge

        config = merge(self.shared_config(algo, dataset, seed), self.method_train.get(algo, {}))
        return merge(config, self.kind_train.get(kind or "", {}).get(algo, {}))

    def kind_of(self, name: str) -> str | None:
        """The kind of the dataset named `name` (None: not one of `datasets`)."""
        return next((spec.kind for spec in self.datasets if spec.name == name), None)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["train"] = self.train.to_dict()
        return out


# ------------------------------------------------------------------------------------------- controller
def check_kitchen_controller(episodes: int = 50, *, progress: bool = True) -> dict[str, Any]:
    """Run the scripted controller without action noise from `episodes` seeded (reset-noise) starts; report how
    often it completes all four tasks within the env's 280-step limit, per-task rates and steps."""
    from clients.console import progress as progress_bar
    from trainer.datagen.kitchen import COMPLETE_ORDER, make_kitchen_env, run_episode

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
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import BONUS_THRESH, OBS_ELEMENT_GOALS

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
    from trainer.datagen.kitchen import generate_kitchen
    from trainer.datagen.pointmaze import generate_pointmaze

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


# ------------------------------------------------------------------------------------------------- runs
def _key(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _point_name(fraction: float) -> str:
    return f"at-{fraction:g}"


# Steps whose training metrics are averaged into a fit's `final_metrics`.
FINAL_METRIC_STEPS = 50


def _train_project(config: TrainConfig, run_dir: Path, cpu_seconds: float, fractions: list[float]) -> dict:
    """Train one of the project's methods until `cpu_seconds` of process time; a run folder per fraction."""
    from trainer.fit import Trainer
    from trainer.run import CHECKPOINT_FILE, CONFIG_FILE, DATASET_FILE, save_json

    torch.set_num_threads(1)
    trainer = Trainer(config, run_dir)
    points = []
    started = time.process_time()
    marks = list(fractions)
    last: list[dict[str, float]] = []
    while marks:
        # The learning rate follows the CPU-second budget (optim.lr_schedule), not the step count.
        progress = (time.process_time() - started) / cpu_seconds
        last = [*last[-(FINAL_METRIC_STEPS - 1) :], trainer.train_step(progress)]
        spent = time.process_time() - started
        while marks and spent >= marks[0] * cpu_seconds:
            fraction = marks.pop(0)
            point = run_dir / _point_name(fraction)
            point.mkdir(parents=True, exist_ok=True)
            saved = config.to_dict()
            saved["optim"]["steps"] = trainer.step
            (point / CONFIG_FILE).write_text(json.dumps(saved, indent=2) + "\n")
            save_json(point / DATASET_FILE, trainer.dataset_info.__dict__)
            torch.save(trainer.state_dict(), point / CHECKPOINT_FILE)
            points.append({"fraction": fraction, "steps": trainer.step, "cpu_seconds": spent})
    batch = config.optim.batch_size
    # The training metrics (InfoNCE, how often the positive has the lowest energy, ...) of the last steps.
    final = {k: float(np.mean([m[k] for m in last])) for k in last[-1] if k != "lr"} if last else {}
    return {
        "steps": trainer.step,
        "batch_size": batch,
        "samples": trainer.step * batch,
        "points": points,
        "final_metrics": final,
    }


def _train_d3rlpy(
    algo: str, dataset: Path, seed: int, run_dir: Path, cfg: RoboticConfig, fractions: list[float]
):
    from trainer.data.loaders import load_offline_dataset
    from trainer.offline_rl import train_for

    torch.set_num_threads(1)
    run = train_for(
        algo,
        load_offline_dataset(str(dataset)),
        run_dir,
        seed=seed,
        cpu_seconds=cfg.cpu_seconds,
        fractions=tuple(fractions),
        batch_size=cfg.d3rlpy_batch_size,
        data=cfg.train.data,
    )
    points = [
        {"fraction": c["fraction"], "steps": c["steps"], "cpu_seconds": c["cpu_seconds"], "file": c["file"]}
        for c in run.checkpoints
    ]
    batch = cfg.d3rlpy_batch_size
    return {"steps": run.steps, "batch_size": batch, "samples": run.steps * batch, "points": points}


def fit_cached(
    cfg: RoboticConfig,
    name: str,
    dataset: Path,
    algo: str,
    seed: int,
    work: Path,
    train: TrainConfig | None = None,
) -> dict[str, Any]:
    """Train (or find) one run; its folder is keyed by everything the fit depends on. `train`: the project
    method's config when not the protocol's (`cfg.train_config`), as the ablation's rows."""
    fractions = sorted(set(cfg.curve_fractions) | {1.0})
    if algo in PROJECT_ALGOS:
        train = train or cfg.train_config(algo, dataset, seed, cfg.kind_of(name))
        # Keyed without the placement keys, so runs cached before devices existed are found again.
        payload = {"train": without_placement(train.to_dict())}
    elif algo in D3RLPY_ALGOS:
        payload = {"algo": algo, "dataset": str(dataset), "seed": seed, "batch": cfg.d3rlpy_batch_size}
    else:
        raise ValueError(f"unknown method {algo!r}; choose from {', '.join(PROJECT_ALGOS + D3RLPY_ALGOS)}")
    payload.update({"cpu_seconds": cfg.cpu_seconds, "fractions": fractions})
    run_dir = work / "runs" / name / algo / f"seed{seed}-{_key(payload)}"
    done = run_dir / "fit.json"
    if done.is_file():
        return json.loads(done.read_text())
    if cfg.cached_only:
        raise NotCached(f"{name} {algo} seed {seed}")
    run_dir.mkdir(parents=True, exist_ok=True)
    if algo in PROJECT_ALGOS:
        info = _train_project(train, run_dir, cfg.cpu_seconds, fractions)
    else:
        info = _train_d3rlpy(algo, dataset, seed, run_dir, cfg, fractions)
    info.update({"algo": algo, "seed": seed, "run_dir": str(run_dir), "budget_cpu_seconds": cfg.cpu_seconds})
    done.write_text(json.dumps(info, indent=2) + "\n")
    log.info("fit %s seed %d: %d steps in %.0f CPU s", algo, seed, info["steps"], cfg.cpu_seconds)
    return info


def _load(fit: dict[str, Any], fraction: float) -> Any:
    from trainer.offline_rl import load_d3rlpy_policy
    from trainer.run import load_policy

    run_dir = Path(fit["run_dir"])
    if fit["algo"] in D3RLPY_ALGOS:
        point = next(p for p in fit["points"] if p["fraction"] == fraction)
        return load_d3rlpy_policy(run_dir, point["file"])
    return load_policy(run_dir / _point_name(fraction))


def evaluate_cached(
    fit: dict[str, Any],
    fraction: float,
    *,
    seed: int,
    episodes: int,
    eta_inv: float | None,
    work: Path,
    cached_only: bool = False,
    sampler: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Roll out one saved model on env seeds seed .. seed + episodes - 1 (cached). `sampler`: inference
    settings other than the run's own (SamplerSpec fields, e.g. steps, num_samples)."""
    from trainer.evaluate import evaluate

    payload: dict[str, Any] = {
        "run": fit["run_dir"],
        "fraction": fraction,
        "seed": seed,
        "episodes": episodes,
        "eta": eta_inv,
    }
    if sampler:
        # Only when set, so the evaluations of the runs' own settings keep their keys.
        payload["sampler"] = dict(sorted(sampler.items()))
    file = work / "evals" / f"{_key(payload)}.json"
    if file.is_file():
        return json.loads(file.read_text())
    if cached_only:
        raise NotCached(f"evaluation of {fit['run_dir']} at {fraction:g} on env seeds {seed}+")
    torch.set_num_threads(1)
    policy = _load(fit, fraction)
    overrides = {**(sampler or {}), **({} if eta_inv is None else {"eta_inv": eta_inv})}
    started = time.process_time()
    report = evaluate(policy, episodes=episodes, seed=seed, parallel=episodes, progress=False, **overrides)
    returns = [r.total_return for r in report.results]
    out = {
        **payload,
        "mean_return": report.mean_return,
        "normalized_score": report.normalized_score,
        "success_rate": report.success_rate,
        "returns": returns,
        "eval_cpu_seconds": time.process_time() - started,
    }
    file.parent.mkdir(parents=True, exist_ok=True)
    file.write_text(json.dumps(out) + "\n")
    return out


def selection_evaluation(
    fit: dict, eta: float, cfg: RoboticConfig, work: Path, sampler: dict | None = None
) -> dict:
    """A fit's (cached) evaluation on the selection episodes (never the test ones) at one tilt."""
    return evaluate_cached(
        fit,
        1.0,
        seed=SELECTION_SEED_BASE,
        episodes=cfg.selection_episodes,
        eta_inv=eta,
        work=work,
        cached_only=cfg.cached_only,
        sampler=sampler,
    )


def mean_and_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error of the mean (over seeds, or over episodes); the SE of one value is 0."""
    arr = np.asarray(values, dtype=float)
    se = float(arr.std(ddof=1) / np.sqrt(len(arr))) if len(arr) > 1 else 0.0
    return float(arr.mean()), se


def _selection_returns(fit: dict, eta: float, cfg: RoboticConfig, work: Path) -> list[float]:
    """Returns of a fit on the selection episodes at one tilt, with the method's inference settings."""
    return selection_evaluation(fit, eta, cfg, work, sampler=cfg.inference_for(fit["algo"]))["returns"]


def _selection_return(fit: dict, eta: float, cfg: RoboticConfig, work: Path) -> float:
    return float(np.mean(_selection_returns(fit, eta, cfg, work)))


# How the page says each selection rule picks.
_RULE_TEXT = {
    "best": "the one with the highest mean return",
    "one_se": "the least tilt whose mean return is within one standard error (over the selection episodes) of "
    "the highest",
}


def pick_eta(grid: Sequence[float], means: dict[str, float], errors: dict[str, float], rule: str) -> float:
    """eta_inv from its selection returns' means and standard errors (keyed by str(eta)), `grid` listed from the
    least tilt up: the highest mean ("best"; ties: the first listed), or the least tilt within one standard error
    of it ("one_se")."""
    _check_selection_rule(rule)
    best = max(grid, key=lambda eta: means[str(eta)])
    if rule == "best":
        return float(best)
    floor = means[str(best)] - errors[str(best)]
    return float(next(eta for eta in grid if means[str(eta)] >= floor))


def select_eta(
    cfg: RoboticConfig, name: str, dataset: Path, algo: str, work: Path
) -> tuple[float | None, dict[str, float], dict[str, float]]:
    """eta_inv of `algo` picked on the selection seed's model and the selection episodes by `cfg.selection_rule`
    (None: no choice), with the mean return and its standard error over those episodes per candidate."""
    grid = cfg.eta_grid.get(algo)
    if not grid:
        return None, {}, {}
    fit = fit_cached(cfg, name, dataset, algo, cfg.selection_seed, work)
    got = {str(eta): _selection_returns(fit, eta, cfg, work) for eta in grid}
    stats = {eta: mean_and_se(returns) for eta, returns in got.items()}
    means = {eta: mean for eta, (mean, _) in stats.items()}
    errors = {eta: se for eta, (_, se) in stats.items()}
    return pick_eta(grid, means, errors, cfg.selection_rule), means, errors


def test_row(
    cfg: RoboticConfig, spec: DatasetSpec, path: Path, algo: str, seed: int, eta: float | None, work: Path
) -> dict[str, Any]:
    """Fit (or find) one test run, score it on its test episodes and its curve points: one results row."""
    fit = fit_cached(cfg, spec.name, path, algo, seed, work)
    base = TEST_SEED_BASE + 1000 * seed

    def score_at(fraction: float, episodes: int) -> dict[str, Any]:
        # The first `episodes` test episodes of the seed, with the method's inference settings.
        return evaluate_cached(
            fit,
            fraction,
            seed=base,
            episodes=episodes,
            eta_inv=eta,
            work=work,
            cached_only=cfg.cached_only,
            sampler=cfg.inference_for(algo),
        )

    test = score_at(1.0, cfg.test_episodes)
    curve = []
    for point in fit["points"]:
        score = test if point["fraction"] == 1.0 else score_at(point["fraction"], cfg.curve_episodes)
        curve.append(
            {
                "fraction": point["fraction"],
                "cpu_seconds": point["cpu_seconds"],
                "steps": point["steps"],
                "mean_return": score["mean_return"],
                "normalized_score": score["normalized_score"],
                "episodes": len(score["returns"]),
            }
        )
    row = {
        "dataset": spec.name,
        "algo": algo,
        "seed": seed,
        "eta_inv": eta,
        "budget_cpu_seconds": cfg.cpu_seconds,
        "steps": fit["steps"],
        "batch_size": fit["batch_size"],
        "samples": fit["samples"],
        "test_env_seeds": [base, base + cfg.test_episodes - 1],
        "mean_return": test["mean_return"],
        "normalized_score": test["normalized_score"],
        "success_rate": test["success_rate"],
        "returns": test["returns"],
        "eval_cpu_seconds": test["eval_cpu_seconds"],
        "curve": curve,
        # Relative to the work folder (`--work`), where the run's checkpoints live.
        "run_dir": _relative_to(fit["run_dir"], work),
    }
    if algo == "irvs" and spec.kind == "kitchen":
        # kitchen.onnx is chosen among these on the selection episodes, never on the test ones.
        row["selection_return"] = _selection_return(fit, eta, cfg, work)
    log.info("%s %s seed %d: return %.3f", spec.name, algo, seed, row["mean_return"])
    return row


def _relative_to(path: str, root: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(Path(root).resolve()))
    except ValueError:
        return path


def _or_missing(fn: Any, *args: Any) -> Any:
    """fn(*args), or the NotCached sentence of a cached-only run."""
    try:
        return fn(*args)
    except NotCached as missing:
        return missing


def _generate(spec: DatasetSpec, root: Path, cached_only: bool) -> tuple[Path, float]:
    """`generate` as a task (no progress bar in a worker process: the run's own bar counts tasks)."""
    return generate(spec, root, progress=False, cached_only=cached_only)


def _check_controller(episodes: int) -> dict[str, Any]:
    return check_kitchen_controller(episodes, progress=False)


# Rough seconds per environment step, of the simulation and of one policy call's share in a batched evaluation,
# as measured on a 2-core AVX2 machine (kitchen physics about 4 ms a step; energy models' 20-step Langevin chains
# about 5 ms). They only order the tasks (`Task.cost`): no result depends on them.
SIM_STEP_SECONDS = {"kitchen": 4e-3, "pointmaze": 2e-4}
POLICY_STEP_SECONDS = {"irvs": 5e-3, "ibc": 3e-3}
OTHER_POLICY_STEP_SECONDS = 2e-4
# Environment steps of an episode (the registered time limits), for the estimates only.
EPISODE_STEPS = {"kitchen": 280, "umaze": 300, "medium": 600}


def _episode_steps(spec: DatasetSpec) -> int:
    return EPISODE_STEPS["kitchen" if spec.kind == "kitchen" else spec.maze]


def estimated_seconds(cfg: RoboticConfig, spec: DatasetSpec, algo: str | None, task: str) -> float:
    """A rough CPU-second estimate of one task of the run (`Task.cost`): "data", "selection" (with a test row it
    releases) or "test"."""
    steps, sim = _episode_steps(spec), SIM_STEP_SECONDS.get(spec.kind, 0.0)
    if task == "data":
        return spec.episodes * steps * sim
    per_episode = steps * (sim + POLICY_STEP_SECONDS.get(algo or "", OTHER_POLICY_STEP_SECONDS))
    test_episodes = cfg.test_episodes + len(cfg.curve_fractions) * cfg.curve_episodes
    if algo == "irvs" and spec.kind == "kitchen":
        test_episodes += cfg.selection_episodes  # the score kitchen.onnx is chosen by
    test = cfg.cpu_seconds + test_episodes * per_episode
    if task == "test":
        return test
    grid = len(cfg.eta_grid.get(algo or "", ()))
    return cfg.cpu_seconds + grid * cfg.selection_episodes * per_episode + test


class _DatasetRun:
    """One dataset's part of the run as tasks: its data; then the selection of each tuned method and the test
    rows of the untuned ones; then the tuned methods' test rows once their eta_inv is chosen. `on_finished` is
    called once everything of the dataset is in."""

    def __init__(
        self, cfg: RoboticConfig, spec: DatasetSpec, work: Path, on_task: Any, on_finished: Any
    ) -> None:
        self.cfg, self.spec, self.work = cfg, spec, work
        self.on_task, self.on_finished = on_task, on_finished
        self.tuned = [algo for algo in cfg.algos if cfg.eta_grid.get(algo)]
        self.path: Path | None = None
        self.info: dict[str, Any] | None = None
        self.selection: dict[str, dict[str, Any]] = {}
        self.rows: dict[tuple[str, int], dict[str, Any]] = {}
        self.missing: dict[tuple[str, int], str] = {}
        self.pending = 0
        self.finished = False

    @property
    def tasks(self) -> int:
        """How many tasks the dataset has in all (the progress bar's share)."""
        return 1 + len(self.tuned) + len(self.cfg.algos) * len(self.cfg.seeds)

    def start(self) -> Task:
        # The data releases everything else of the dataset: its cost counts its longest follow-up too.
        follow = max(
            (
                estimated_seconds(self.cfg, self.spec, algo, "selection" if algo in self.tuned else "test")
                for algo in self.cfg.algos
            ),
            default=0.0,
        )
        return self._task(
            _generate,
            self.spec,
            self.work / "data",
            self.cfg.cached_only,
            then=self._generated,
            cost=estimated_seconds(self.cfg, self.spec, None, "data") + follow,
        )

    def _task(self, fn: Any, *args: Any, then: Any, cost: float) -> Task:
        self.pending += 1

        def after(got: Any) -> list[Task]:
            follow = then(got)
            self.pending -= 1
            self.on_task(1)
            if self.pending == 0:
                self.finished = True
                self.on_finished()
            return follow

        return Task(_or_missing, (fn, *args), after, cost)

    def _generated(self, got: Any) -> list[Task]:
        if isinstance(got, NotCached):
            self.missing[("", -1)] = str(got)
            self.on_task(self.tasks - 1)
            return []
        self.path, cpu = got
        self.info = {**asdict(self.spec), "cpu_seconds": cpu, **dataset_stats(self.path)}
        name, cfg = self.spec.name, self.cfg
        selections = [
            self._task(
                select_eta,
                cfg,
                name,
                self.path,
                algo,
                self.work,
                then=self._selected(algo),
                cost=estimated_seconds(cfg, self.spec, algo, "selection"),
            )
            for algo in self.tuned
        ]
        untuned = [t for algo in cfg.algos if algo not in self.tuned for t in self._tests(algo, None)]
        return selections + untuned

    def _selected(self, algo: str) -> Any:
        def then(got: Any) -> list[Task]:
            if isinstance(got, NotCached):
                self.missing[(algo, -1)] = f"{self.spec.name} {algo} selection"
                self.on_task(len(self.cfg.seeds))
                return []
            eta, scores, errors = got
            self.selection[algo] = {"eta_inv": eta, "selection_returns": scores, "selection_se": errors}
            return self._tests(algo, eta)

        return then

    def _tests(self, algo: str, eta: float | None) -> list[Task]:
        return [
            self._task(
                test_row,
                self.cfg,
                self.spec,
                self.path,
                algo,
                seed,
                eta,
                self.work,
                then=self._tested(algo, seed),
                cost=estimated_seconds(self.cfg, self.spec, algo, "test"),
            )
            for seed in self.cfg.seeds
        ]

    def _tested(self, algo: str, seed: int) -> Any:
        def then(got: Any) -> list[Task]:
            if isinstance(got, NotCached):
                self.missing[(algo, seed)] = f"{self.spec.name} {algo} seed {seed}"
            else:
                self.rows[(algo, seed)] = got
            return []

        return then

    def results(self) -> dict[str, Any]:
        """rows, selection and missing cells in the protocol's order (methods, then seeds), whatever order the
        tasks ended in."""
        order = [(algo, seed) for algo in self.cfg.algos for seed in self.cfg.seeds]
        missing = [
            self.missing[k] for k in [("", -1)] + [(a, -1) for a in self.tuned] + order if k in self.missing
        ]
        return {
            "rows": [self.rows[k] for k in order if k in self.rows],
            "selection": {a: self.selection[a] for a in self.tuned if a in self.selection},
            "missing": missing,
        }


def run_robotic(
    work: Path,
    config: RoboticConfig,
    *,
    progress: bool = True,
    skip_controller: bool = False,
    command: str = "trainer reproduce robotic",
    on_dataset: Any = None,
) -> dict[str, Any]:
    """The whole protocol as one task graph (`config.jobs` processes): the controller check, every dataset's
    data, selections and test rows, each started as soon as what it needs is there; `on_dataset(results)` after
    each dataset is complete (results holds the complete ones, in the config's order). Each invocation's wall
    and CPU seconds are appended to WORK/timings.jsonl and given in results["timings"]."""
    from clients.console import progress as progress_bar

    work.mkdir(parents=True, exist_ok=True)
    timing = _Timing(work, config)
    results: dict[str, Any] = {
        "command": command,
        "config": config.to_dict(),
        "machine": machine(),
        "controller": None,
        "datasets": {},
        "selection": {},
        "rows": [],
        "missing": [],
    }
    tasks: list[Task] = []
    controller_file = work / f"controller-{config.controller_episodes}-v{CONTROLLER_VERSION}.json"
    if not skip_controller:
        if controller_file.is_file():
            results["controller"] = json.loads(controller_file.read_text())
        elif config.cached_only:
            results["missing"].append("kitchen controller check")
        else:

            def checked(report: dict[str, Any]) -> list[Task]:
                controller_file.write_text(json.dumps(report))
                results["controller"] = report
                advance(1)
                return []

            cost = config.controller_episodes * EPISODE_STEPS["kitchen"] * SIM_STEP_SECONDS["kitchen"]
            tasks.append(Task(_check_controller, (config.controller_episodes,), checked, cost))
    runs: list[_DatasetRun] = []

    def assemble() -> dict[str, Any]:
        out = {**results, "datasets": {}, "selection": {}, "rows": [], "missing": list(results["missing"])}
        for run in runs:
            if not run.finished:
                continue
            got = run.results()
            if run.info is not None:
                out["datasets"][run.spec.name] = run.info
                out["selection"][run.spec.name] = got["selection"]
            out["rows"] += got["rows"]
            out["missing"] += got["missing"]
        out["timings"] = timing.history()
        return out

    def finished() -> None:
        if on_dataset is not None:
            on_dataset(assemble())

    def advance(tasks: int) -> None:
        bar.update(tasks)
        timing.tasks += tasks
        timing.record(complete=False)

    runs = [_DatasetRun(config, spec, work, advance, finished) for spec in config.datasets]
    tasks += [run.start() for run in runs]
    total = len(tasks) - len(runs) + sum(run.tasks for run in runs)
    with progress_bar(total=total, desc="robotic tasks", unit="task", disable=not progress) as bar:
        run_graph(tasks, config.jobs)
    timing.record(complete=True)
    return assemble()


def _cpu_with_children() -> float:
    """CPU seconds of this process and of its ended child processes (the workers, once they exit)."""
    import resource

    usage = [resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]
    return sum(u.ru_utime + u.ru_stime for u in usage)


class _Timing:
    """Wall and CPU seconds of each invocation on a work folder, one line each in WORK/timings.jsonl, rewritten
    after every finished task: a run that is killed keeps its line (`complete` false, its wall up to its last
    finished task; its workers' CPU seconds are counted only once they exit), so the time a run from an empty
    folder took is the sum of its lines even when it was stopped and resumed. Invocations running side by side
    on one folder each keep their own line."""

    FILE = "timings.jsonl"

    def __init__(self, work: Path, config: RoboticConfig) -> None:
        self.file = work / self.FILE
        own = {self.FILE, f"{self.FILE}.lock", self.file.with_suffix(".tmp").name}
        self.from_nothing = not any(p.name not in own for p in work.iterdir()) and not self.history()
        self.config = config
        self.started = time.time()
        self.id = uuid.uuid4().hex
        self.wall = time.perf_counter()
        self.cpu = _cpu_with_children()
        self.load = os.getloadavg()[0]
        self.tasks = 0

    def record(self, complete: bool) -> None:
        import fcntl

        entry = {
            "id": self.id,
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.started)),
            "wall_seconds": round(time.perf_counter() - self.wall, 3),
            "cpu_seconds": round(_cpu_with_children() - self.cpu, 3),
            "complete": complete,
            "tasks_done": self.tasks,
            "from_empty_work": self.from_nothing,
            "cached_only": self.config.cached_only,
            "jobs": self.config.jobs,
            "cpu_count": os.cpu_count(),
            "datasets": [d.name for d in self.config.datasets],
            "load_average_start": round(self.load, 2),
            "load_average_end": round(os.getloadavg()[0], 2),
        }
        # Another invocation on the same folder may be writing its own line: read, replace ours, write, locked.
        with (self.file.parent / f"{self.FILE}.lock").open("w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            lines = [e for e in self.history() if e.get("id") != self.id]
            tmp = self.file.with_suffix(".tmp")
            tmp.write_text("".join(json.dumps(e) + "\n" for e in [*lines, entry]))
            tmp.replace(self.file)

    def history(self) -> list[dict[str, Any]]:
        if not self.file.is_file():
            return []
        return [json.loads(line) for line in self.file.read_text().splitlines() if line.strip()]


def machine() -> str:
    flags = []
    try:
        cpuinfo = Path("/proc/cpuinfo").read_text()
        flags = [f for f in ("amx_bf16", "amx_int8", "avx512_bf16") if f in cpuinfo]
    except OSError:
        pass
    return (
        f"{platform.processor() or platform.machine()}, CPU flags {', '.join(flags) or 'none of amx/avx512_bf16'}, "
        "one torch thread per run"
    )


def dataset_stats(path: Path) -> dict[str, Any]:
    """What the page says about a dataset: size, return spread and (kitchen) how many episodes hold k tasks."""
    from trainer.data.loaders import load_offline_dataset, summarize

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


# -------------------------------------------------------------------------------------------------- doc
def _score(row: dict[str, Any]) -> float:
    return row["normalized_score"] if row["normalized_score"] is not None else row["mean_return"]


def cells(results: dict[str, Any]) -> dict[str, dict[str, dict[str, Any]]]:
    """dataset -> method -> mean and standard error of the normalised score over seeds, and the rest."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for row in results["rows"]:
        out.setdefault(row["dataset"], {}).setdefault(row["algo"], {"rows": []})["rows"].append(row)
    for methods in out.values():
        for cell in methods.values():
            rows = cell["rows"]
            cell["score"], cell["se"] = mean_and_se([_score(r) for r in rows])
            cell["return"], cell["return_se"] = mean_and_se([r["mean_return"] for r in rows])
            cell["steps"] = float(np.mean([r["steps"] for r in rows]))
            cell["samples"] = float(np.mean([r["samples"] for r in rows]))
            cell["success"] = float(np.mean([r["success_rate"] for r in rows]))
    return out


def claims(results: dict[str, Any]) -> list[tuple[str, bool, str]]:
    """Per dataset: IRvS >= every other method within one standard error of the difference."""
    out = []
    algos, seeds = results["config"]["algos"], len(results["config"]["seeds"])
    for name, methods in cells(results).items():
        # Only where every method has every tested seed: a claim over a partial table would not mean much.
        if "irvs" not in methods or any(len(methods.get(a, {"rows": []})["rows"]) < seeds for a in algos):
            continue
        irvs = methods["irvs"]
        behind = []
        for algo, cell in methods.items():
            if algo == "irvs":
                continue
            slack = float(np.hypot(irvs["se"], cell["se"]))
            if irvs["score"] < cell["score"] - slack:
                behind.append(f"{LABELS[algo]} {cell['score']:.1f} ± {cell['se']:.1f}")
        best_other = max((a for a in methods if a != "irvs"), key=lambda a: methods[a]["score"])
        measured = (
            f"IRvS {irvs['score']:.1f} ± {irvs['se']:.1f}; best other {LABELS[best_other]} "
            f"{methods[best_other]['score']:.1f} ± {methods[best_other]['se']:.1f}"
        )
        if behind:
            measured += "; ahead of IRvS by more than the slack: " + ", ".join(behind)
        out.append((f"{name}: IRvS ≥ every other method (one SE of slack)", not behind, measured))
    return out


def plot_curves(results: dict[str, Any], folder: Path) -> list[Path]:
    """One PNG per dataset: normalised score against training CPU seconds, every method on one axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    for name, methods in cells(results).items():
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        for algo, cell in methods.items():
            fractions = sorted({p["fraction"] for r in cell["rows"] for p in r["curve"]})
            xs, ys, es = [], [], []
            for fraction in fractions:
                points = [p for r in cell["rows"] for p in r["curve"] if p["fraction"] == fraction]
                xs.append(float(np.mean([p["cpu_seconds"] for p in points])))
                mean, se = mean_and_se([_score(p) for p in points])
                ys.append(mean)
                es.append(se)
            ax.errorbar(xs, ys, yerr=es, marker="o", capsize=3, label=LABELS.get(algo, algo))
        ax.set_xlabel("training CPU seconds (one thread)")
        ax.set_ylabel("normalised score")
        ax.set_title(name)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        file = folder / f"{name}-curve.png"
        fig.savefig(file, dpi=100)
        plt.close(fig)
        files.append(file)
    return files


def best_kitchen_irvs(results: dict[str, Any]) -> dict[str, Any] | None:
    """The kitchen IRvS row with the highest return on the selection episodes (never on test episodes)."""
    rows = [r for r in results["rows"] if r["algo"] == "irvs" and "selection_return" in r]
    if not rows:
        return None
    return max(rows, key=lambda r: r["selection_return"])


def export_kitchen(results: dict[str, Any], out: Path, work: Path) -> Path | None:
    """Export the kitchen IRvS run chosen on selection episodes (`best_kitchen_irvs`) to `out`, with its selected
    eta_inv as the card's sampler default and the card's `evaluation` saying how it was chosen and scored."""
    from trainer.export import export_policy
    from trainer.run import load_policy

    best = best_kitchen_irvs(results)
    if best is None:
        return None
    policy = load_policy(Path(work) / best["run_dir"] / _point_name(1.0))
    # The card's sampler is the one the run was scored with: the method's inference settings and the chosen tilt.
    inference = results["config"].get("method_inference", {}).get("irvs", {})
    policy.config.inference = policy.config.inference.replace(**inference, eta_inv=best["eta_inv"])
    evaluation = {
        "protocol": results["command"],
        "dataset": best["dataset"],
        "budget_cpu_seconds": best["budget_cpu_seconds"],
        "steps": best["steps"],
        "samples": best["samples"],
        "seed": best["seed"],
        "eta_inv": best["eta_inv"],
        "chosen_by": "mean return on the selection episodes among the kitchen IRvS runs",
        "selection_return": best["selection_return"],
        "test_episodes": len(best["returns"]),
        "test_env_seeds": best["test_env_seeds"],
        "test_return": best["mean_return"],
        "test_normalized_score": best["normalized_score"],
    }
    return export_policy(policy, out, evaluation=evaluation)


def from_nothing_hours(timings: list[dict[str, Any]]) -> tuple[float, int] | None:
    """Wall hours from an empty work folder to the first complete (not cached-only) run, and how many timing
    lines that spans; None when the first line did not start from an empty folder or no run has completed."""
    if not timings or not timings[0]["from_empty_work"]:
        return None
    wall = 0.0
    for count, t in enumerate(timings, start=1):
        wall += t["wall_seconds"]
        if t.get("complete", True) and not t["cached_only"]:
            return wall / 3600, count
    return None


def timings_section(timings: list[dict[str, Any]]) -> list[str]:
    """How long the command took: every invocation on the work folder behind this page (the first one from an
    empty folder, when it was), wall and CPU hours."""
    if not timings:
        return []
    lines = [
        "## How long it takes",
        "",
        "Every invocation on the work folder behind this page (`WORK/timings.jsonl`); a stopped run resumes from "
        "its cache, so a run from nothing may span several lines (a stopped line counts its wall up to its last "
        "finished task). CPU hours count this process and its workers (of a stopped line, only this process).",
        "",
        *(
            []
            if timings[0]["from_empty_work"]
            else [
                "The first line below did not start from an empty folder: what ran before it was not timed.",
                "",
            ]
        ),
        *(
            []
            if (total := from_nothing_hours(timings)) is None
            else [
                f"From an empty work folder to a complete run: **{total[0]:.2f} h** of wall "
                f"({'the first line' if total[1] == 1 else f'the first {total[1]} lines'} below).",
                "",
            ]
        ),
        "| started (UTC) | from an empty work folder | cached only | ended | datasets | jobs / cores | wall h | "
        "CPU h | load average at start |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for t in timings:
        lines.append(
            f"| {t['started']} | {'yes' if t['from_empty_work'] else 'no'} | {'yes' if t['cached_only'] else 'no'} "
            f"| {'done' if t.get('complete', True) else 'stopped'} ({t.get('tasks_done', '-')} tasks) "
            f"| {len(t['datasets'])} | {t['jobs']} / {t['cpu_count']} | {t['wall_seconds'] / 3600:.2f} | "
            f"{t['cpu_seconds'] / 3600:.2f} | {t['load_average_start']:.1f} |"
        )
    return [*lines, ""]


def write_results_json(results: dict[str, Any], folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    file = folder / "results.json"
    file.write_text(json.dumps(results, indent=1) + "\n")
    return file


def write_doc(
    results: dict[str, Any], path: Path, *, command: str, ablation: dict[str, Any] | None = None
) -> Path:
    cfg = results["config"]
    train = cfg["train"]
    folder = path.parent / "robotic"
    curves = plot_curves(results, folder)
    table = cells(results)
    lines = [
        "# Robotic results: PointMaze and FrankaKitchen, every method at the same CPU budget",
        "",
        f"Regenerate with `{command}`; `trainer reproduce robotic --doc-only` rewrites this page from "
        "`docs/results/robotic/results.json` (one row per dataset, method and training seed) without training. "
        f"Machine: {results['machine']}.",
        "",
        "## Protocol",
        "",
        f"- **Budget**: every run trains for **{cfg['cpu_seconds']:.0f} CPU seconds** (process time, one torch "
        "thread, data loading excluded), whatever its steps cost; the tables give the steps and samples that "
        "bought.",
        f"- **Seeds**: training seeds {', '.join(map(str, cfg['seeds']))} are tested; seed {cfg['selection_seed']} "
        f"only selects. eta_inv is picked per dataset on the selection seed's model over {cfg['selection_episodes']} "
        f"selection episodes (env seeds {SELECTION_SEED_BASE}+): IRvS from {list(cfg['eta_grid'].get('irvs', []))}, "
        f"RvS from {list(cfg['eta_grid'].get('rvs', []))}, {_RULE_TEXT[cfg.get('selection_rule', 'best')]}. "
        "Nothing else is tuned per dataset: the other settings are "
        "the configuration below (its per-method settings were measured on selection-only training seeds and the "
        "selection episodes, never on test ones) and d3rlpy 2.7.0's defaults.",
        f"- **Test**: {cfg['test_episodes']} episodes per training seed (env seeds {TEST_SEED_BASE} + 1000·seed + i, "
        "disjoint from the selection episodes and the data's seeds); score = mean over episodes, then mean ± "
        "standard error over the training seeds. Normalised score = 100·(R − min)/(max − min) with the dataset's "
        "reference scores (kitchen 0 / 4, so 25 per task).",
        f"- **Curves**: models saved at {', '.join(f'{f:g}' for f in cfg['curve_fractions'])} of the budget are "
        f"scored on the first {cfg['curve_episodes']} test episodes of their seed; the last point is the test "
        "score.",
        "- **Same data, units, rollouts for all**: d3rlpy's algorithms get the project's episodes (its own loader, "
        "Minari's extra observation dropped), the project's observation standardisation and min-max action "
        "scaling (d3rlpy's `StandardObservationScaler` and `MinMaxActionScaler` built from the project's "
        "`Normalization`), no reward scaling (sparse 0/1 and 0-4 rewards), and are rolled out by "
        "`trainer.evaluate.evaluate` on the same env seeds.",
        "- **Evaluation noise**: kitchen episodes start from a seeded perturbation of FrankaKitchen-v1's fixed "
        "reset (`irvs/FrankaKitchen-v1`, `reset_noise` robot 0.5 / object 1.0: robot joints up to ±0.05 rad, "
        "kettle and slide cabinet ±5 mm, on top of the env's own observation noise), the data's too; PointMaze "
        "draws the goal and start cell per seed and adds its ±0.25 position noise. So the "
        f"{cfg['test_episodes']} test episodes of a seed are {cfg['test_episodes']} different episodes.",
        "",
    ]
    if cfg.get("reduced"):
        lines += [f"**Reduced run.** {cfg['reduced']}", ""]
    if results.get("missing"):
        lines += [
            "**Not run yet** (the command above trains and scores them, reusing everything cached): "
            + "; ".join(results["missing"])
            + ".",
            "",
        ]
    rows = claims(results)
    from trainer.experiments.report import claims_table

    lines += ["## Which claims hold", ""]
    lines += [*claims_table(rows), ""] if rows else ["No dataset has every method at every seed yet.", ""]
    lines += [
        "Slack: IRvS counts as ≥ a method when its mean is at most one standard error of the difference "
        "(√(SE₁² + SE₂²), over training seeds) below it. A dataset gets a claim only once every method has "
        "every tested seed.",
        "",
    ]
    lines += [
        "## Results",
        "",
        "| dataset | method | normalised score (± SE) | mean return | success | eta_inv | steps | samples |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, methods in table.items():
        for algo in cfg["algos"]:
            if algo not in methods:
                continue
            cell = methods[algo]
            eta = cell["rows"][0]["eta_inv"]
            lines.append(
                f"| {name} | {LABELS[algo]} | {cell['score']:.1f} ± {cell['se']:.1f} (n={len(cell['rows'])}) | "
                f"{cell['return']:.2f} | {cell['success']:.0%} | {'-' if eta is None else f'{eta:g}'} | "
                f"{cell['steps']:.0f} | {cell['samples']:.0f} |"
            )
    lines += [""]
    for file in curves:
        lines += [f"![{file.stem}](robotic/{file.name})", ""]
    if results.get("selection"):
        lines += [
            "### Selection (selection seed, selection episodes: mean return ± SE over the episodes, per eta_inv)",
            "",
        ]
        for name, per_algo in results["selection"].items():
            for algo, sel in per_algo.items():
                errors = sel.get("selection_se", {})
                got = ", ".join(
                    f"{k}: {v:.2f}" + (f" ± {errors[k]:.2f}" if k in errors else "")
                    for k, v in sel["selection_returns"].items()
                )
                lines.append(f"- {name}, {LABELS[algo]}: {got} → **{sel['eta_inv']:g}**")
        lines += [""]
    best = best_kitchen_irvs(results)
    if best is not None:
        lines += [
            "## kitchen.onnx",
            "",
            f"`models/kitchen.onnx` is the IRvS run with the best return on the selection episodes among the "
            f"kitchen IRvS runs: {best['dataset']}, training seed {best['seed']}, {best['budget_cpu_seconds']:.0f} "
            f"CPU s ({best['steps']} steps), eta_inv {best['eta_inv']:g}; selection return "
            f"{best['selection_return']:.2f} tasks, **test score {best['normalized_score']:.1f}** "
            f"({best['mean_return']:.2f} tasks over {len(best['returns'])} test episodes). Its card says the same.",
            "",
        ]
    if results.get("controller"):
        c = results["controller"]
        per_task = ", ".join(f"{k} {v:.0%}" for k, v in c["per_task_rate"].items())
        lines += [
            "## Scripted kitchen controller",
            "",
            f"{c['episodes']} seeded episodes (reset noise as above, no action noise, 280-step limit): all four "
            f"tasks in **{c['all_four_rate']:.0%}**; per task: {per_task}; mean length {c['mean_steps']:.0f} steps "
            f"(longest {c['max_steps']}).",
            "",
        ]
    from trainer.experiments.robotic_ablation import ablation_section

    lines += ablation_section(ablation, cfg["cpu_seconds"])
    lines += timings_section(results.get("timings") or [])
    lines += [
        "## Datasets",
        "",
        "| dataset | episodes | transitions | mean length | terminated | return mean [min, max] | "
        "episodes with 0/1/2/3/4 tasks | reference min / max | CPU s to make |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, d in results["datasets"].items():
        by_tasks = (
            "/".join(str(v) for v in d["episodes_by_tasks"].values()) if "episodes_by_tasks" in d else "-"
        )
        lines.append(
            f"| {name} | {d['episodes']} | {d['transitions']} | {d['mean_length']:.0f} | {d['terminated']} | "
            f"{d['return_mean']:.2f} [{d['return_min']:.0f}, {d['return_max']:.0f}] | {by_tasks} | "
            f"{d['ref_min_score']:.2f} / {d['ref_max_score']:.2f} | {d['cpu_seconds']:.0f} |"
        )
    lines += [
        "",
        "- PointMaze (`trainer datagen pointmaze`): a BFS waypoint planner and a PD controller; `mixed` is a third "
        "expert (action noise σ 0.1), a third noisy (σ 0.5), a third wandering to random cells. Sparse reward "
        "(steps at the goal). Reference scores are this project's own (uniform random policy, noise-free planner), "
        "so these scores are not comparable with published maze2d numbers, and a good episode can score above 100.",
        "- FrankaKitchen (`trainer datagen kitchen`): a scripted damped-least-squares IK controller, action noise σ "
        "0.05. As in D4RL, every episode works four objects, and the target tasks it does come in the complete "
        "order (microwave, kettle, light switch, slide cabinet); in `partial` and `mixed` some of the four are "
        "replaced by another object (a burner knob or the hinge cabinet: touched, not worked). `partial`: half the "
        "episodes do all four target tasks, the rest two or three; `mixed`: one to three, never all four (every "
        "target task follows its predecessor somewhere in the data, so a policy can stitch all four). Episodes "
        "short of all four then reach for random hand positions, so every partial/mixed episode runs to the env's "
        "280-step limit, as evaluation does.",
        "",
        "## Configuration",
        "",
        f"- project methods: {train['network']['width']}×{train['network']['depth']} nets, batch "
        f"{train['optim']['batch_size']}, Adam lr {train['optim']['lr']} (×{train['optim']['lr_decay']} every "
        f"{train['optim']['lr_decay_steps']} steps), returns {train['data']['return_definition']}",
        f"- IRvS and IBC (the cpu preset's energy settings): spectral norm {train['network']['spectral_norm']}, "
        f"gradient penalty weight {train['ebm']['grad_penalty_weight']}; "
        f"{train['ebm']['num_counter_examples']} counter-examples from {train['ebm']['train_sampler']['steps']}-step "
        f"Langevin; inference {train['inference']['num_samples']} chains × {train['inference']['steps']} steps",
        *(
            f"- {LABELS.get(algo, algo)}'s own settings (over the shared ones above): "
            f"`{json.dumps(over, sort_keys=True)}`"
            for algo, over in cfg.get("method_train", {}).items()
            if over
        ),
        *(
            f"- {LABELS.get(algo, algo)}'s own settings on the {kind} datasets (over the above): "
            f"`{json.dumps(over, sort_keys=True)}`"
            for kind, methods in cfg.get("kind_train", {}).items()
            for algo, over in methods.items()
            if over
        ),
        *(
            f"- {LABELS.get(algo, algo)}'s own inference settings, at every evaluation and in kitchen.onnx's card: "
            f"`{json.dumps(over, sort_keys=True)}`"
            for algo, over in cfg.get("method_inference", {}).items()
            if over
        ),
        *(
            [
                "- Why the return-conditioned methods scale G by percentiles: on the kitchen data the average "
                "return-to-go peaks where a task completes near an episode's end (G up to 1.0, while most G lie "
                "near 0), so min-max scaling puts nearly every G next to -1 and a counter-example with another G "
                "is told apart by G alone. The 2nd and 98th percentiles map to -1 and 1 instead (beyond them G is "
                "clipped); on PointMaze they are the min and max, so its G is the same either way "
                "(`docs/results/return-scaling.md`; `python -m trainer.diagnostics DATASET` prints both "
                "scalings' spread for a dataset)."
            ]
            if any(
                over.get("data", {}).get("return_scaling") == "percentile"
                for over in cfg.get("method_train", {}).values()
            )
            else []
        ),
        f"- RvS: {train['rvs']['num_atoms']}-atom p(G|s), {train['rvs']['width']}×{train['rvs']['depth']} MLPs",
        f"- d3rlpy 2.7.0 IQL, TD3+BC, CQL: library defaults, batch {cfg['d3rlpy_batch_size']}",
        "",
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path
