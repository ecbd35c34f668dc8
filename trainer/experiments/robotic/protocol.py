"""The robotic protocol's fits, evaluations and choices: every run trained for the same CPU seconds (saved at
fractions of the budget), every roll-out cached under WORK keyed by what it depends on, eta_inv picked on the
selection seed and selection episodes (`pick_eta`), one test row per (dataset, method, seed), and the kitchen
model chosen on selection episodes (`best_kitchen_irvs`, `export_kitchen`)."""

from __future__ import annotations

import json
import logging
import platform
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.config import TrainConfig, without_placement
from trainer.data.loaders import load_offline_dataset
from trainer.evaluate import evaluate
from trainer.experiments.core import cpu_flags, mean_and_se, payload_key, relative_path
from trainer.experiments.robotic.configuration import (
    D3RLPY_ALGOS,
    PROJECT_ALGOS,
    SELECTION_SEED_BASE,
    TEST_SEED_BASE,
    DatasetSpec,
    NotCached,
    RoboticConfig,
    check_selection_rule,
)
from trainer.export import export_policy
from trainer.fit import Trainer
from trainer.offline_rl import load_d3rlpy_policy, train_for
from trainer.run import CHECKPOINT_FILE, CONFIG_FILE, DATASET_FILE, load_policy, save_json

log = logging.getLogger(__name__)


def _point_name(fraction: float) -> str:
    return f"at-{fraction:g}"


# Steps whose training metrics are averaged into a fit's `final_metrics`.
FINAL_METRIC_STEPS = 50


def _train_project(config: TrainConfig, run_dir: Path, cpu_seconds: float, fractions: list[float]) -> dict:
    """Train one of the project's methods until `cpu_seconds` of process time; a run folder per fraction."""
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
    run_dir = work / "runs" / name / algo / f"seed{seed}-{payload_key(payload)}"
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
    paths: bool = False,
) -> dict[str, Any]:
    """Roll out one saved model on env seeds seed .. seed + episodes - 1 (cached). `sampler`: inference
    settings other than the run's own (SamplerSpec fields, e.g. steps, num_samples); `paths`: keep each
    episode's path (the first two observation coordinates of every step, PointMaze's position) in `paths`."""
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
    if paths:
        payload["paths"] = True
    file = work / "evals" / f"{payload_key(payload)}.json"
    if file.is_file():
        return json.loads(file.read_text())
    if cached_only:
        raise NotCached(f"evaluation of {fit['run_dir']} at {fraction:g} on env seeds {seed}+")
    torch.set_num_threads(1)
    policy = _load(fit, fraction)
    overrides = {**(sampler or {}), **({} if eta_inv is None else {"eta_inv": eta_inv})}
    started = time.process_time()
    report = evaluate(
        policy,
        episodes=episodes,
        seed=seed,
        parallel=episodes,
        progress=False,
        record_paths=paths,
        **overrides,
    )
    returns = [r.total_return for r in report.results]
    out = {
        **payload,
        "mean_return": report.mean_return,
        "normalized_score": report.normalized_score,
        "success_rate": report.success_rate,
        "returns": returns,
        "eval_cpu_seconds": time.process_time() - started,
    }
    if paths:
        # Millimetres are enough for a plot, and keep the file small (20 episodes of 600 steps: ~250 kB).
        out["paths"] = [np.round(np.asarray(r.path), 3).tolist() for r in report.results]
        out["successes"] = [bool(r.success) for r in report.results]
    file.parent.mkdir(parents=True, exist_ok=True)
    file.write_text(json.dumps(out) + "\n")
    return out


def selection_evaluation(
    fit: dict,
    eta: float,
    cfg: RoboticConfig,
    work: Path,
    sampler: dict | None = None,
    *,
    fraction: float = 1.0,
    paths: bool = False,
) -> dict:
    """A fit's (cached) evaluation on the selection episodes (never the test ones) at one tilt; `fraction`: the
    model saved at that fraction of the budget (one of the fit's points)."""
    return evaluate_cached(
        fit,
        fraction,
        seed=SELECTION_SEED_BASE,
        episodes=cfg.selection_episodes,
        eta_inv=eta,
        work=work,
        cached_only=cfg.cached_only,
        sampler=sampler,
        paths=paths,
    )


def _selection_returns(fit: dict, eta: float, cfg: RoboticConfig, work: Path) -> list[float]:
    """Returns of a fit on the selection episodes at one tilt, with the method's inference settings."""
    return selection_evaluation(fit, eta, cfg, work, sampler=cfg.inference_for(fit["algo"]))["returns"]


def _selection_return(fit: dict, eta: float, cfg: RoboticConfig, work: Path) -> float:
    return float(np.mean(_selection_returns(fit, eta, cfg, work)))


def pick_eta(grid: Sequence[float], means: dict[str, float], errors: dict[str, float], rule: str) -> float:
    """eta_inv from its selection returns' means and standard errors (keyed by str(eta)), `grid` listed from the
    least tilt up: the highest mean ("best"; ties: the first listed), or the least tilt within one standard error
    of it ("one_se")."""
    check_selection_rule(rule)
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
        "run_dir": relative_path(fit["run_dir"], work),
    }
    if algo == "irvs" and spec.kind == "kitchen":
        # kitchen.onnx is chosen among these on the selection episodes, never on the test ones.
        row["selection_return"] = _selection_return(fit, eta, cfg, work)
    log.info("%s %s seed %d: return %.3f", spec.name, algo, seed, row["mean_return"])
    return row


def machine() -> str:
    """The machine the protocol ran on, as the page and the ablation say it."""
    flags = [name for name, present in cpu_flags().items() if present]
    return (
        f"{platform.processor() or platform.machine()}, CPU flags {', '.join(flags) or 'none of amx/avx512_bf16'}, "
        "one torch thread per run"
    )


def best_kitchen_irvs(results: dict[str, Any]) -> dict[str, Any] | None:
    """The kitchen IRvS row with the highest return on the selection episodes (never on test episodes)."""
    rows = [r for r in results["rows"] if r["algo"] == "irvs" and "selection_return" in r]
    if not rows:
        return None
    return max(rows, key=lambda r: r["selection_return"])


def export_kitchen(results: dict[str, Any], out: Path, work: Path) -> Path | None:
    """Export the kitchen IRvS run chosen on selection episodes (`best_kitchen_irvs`) to `out`, with its selected
    eta_inv as the card's sampler default and the card's `evaluation` saying how it was chosen and scored."""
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
