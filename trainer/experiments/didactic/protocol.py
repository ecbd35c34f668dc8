"""The didactic run: the dataset, the (cached) IRvS fit, the rollouts of every setting and its panels, the learning
curve and the return diagnostics, written to `didactic.json`."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from trainer.datagen.didactic import generate_didactic
from trainer.diagnostics import diagnose, plot_energy_over_return
from trainer.evaluate import evaluate
from trainer.experiments.core import Clock, cached_fit, machine, run_dir_for, save_results
from trainer.experiments.didactic.configuration import GOAL_NAMES, DidacticConfig
from trainer.experiments.didactic.plots import plot_learning_curve, plot_panels
from trainer.run import TrainedPolicy, load_policy

log = logging.getLogger(__name__)


def run_didactic(
    work: Path, docs_dir: Path, config: DidacticConfig, *, progress: bool = True, command: str = ""
) -> dict[str, Any]:
    """Data, the (cached) training run, rollouts and panels; writes `docs_dir/didactic.json` and the PNGs."""
    work, docs_dir = Path(work), Path(docs_dir)
    work.mkdir(parents=True, exist_ok=True)
    docs_dir.mkdir(parents=True, exist_ok=True)
    clock = Clock()
    started = time.perf_counter()
    data_dir = work / f"data-e{config.episodes}-s{config.seed}"
    stamp = data_dir / "complete.json"
    with clock.phase("datagen"):
        if not stamp.is_file():
            path = generate_didactic(
                str(data_dir), episodes=config.episodes, seed=config.seed, progress=progress
            )
            save_results(stamp, {"path": str(path)})
        data_path = json.loads(stamp.read_text())["path"]
    train_config = config.train_config(str(data_path))
    run_dir = run_dir_for(train_config, work, "didactic")
    with clock.phase("train"):
        fit_seconds = cached_fit(train_config, run_dir, progress=progress)
    with clock.phase("evaluate"):
        results = evaluate_didactic(load_policy(run_dir), config, docs_dir, progress=progress)
    results["command"] = command
    results["fit_seconds"] = fit_seconds
    results["total_seconds"] = time.perf_counter() - started
    results["timings"] = clock.snapshot()
    results["machine"] = machine()
    save_results(docs_dir / "didactic.json", results)
    return results


def evaluate_didactic(
    policy: TrainedPolicy, config: DidacticConfig, docs_dir: Path, *, progress: bool = True
) -> dict[str, Any]:
    """Rollouts and Figure 2 panels of every setting for a trained policy."""
    train_config = policy.config
    results: dict[str, Any] = {
        "config": {
            "episodes": config.episodes,
            "seed": config.seed,
            "rollouts": config.rollouts,
            "train": train_config.to_dict(),
            "settings": [asdict(x) for x in config.settings],
        },
        "settings": [],
    }
    for setting in config.settings:
        report = evaluate(
            policy,
            episodes=config.rollouts,
            seed=10_000 + config.seed,
            parallel=config.rollouts,
            progress=progress,
            eta_inv=setting.eta_inv,
            select=setting.select,
        )
        goals = np.array([r.outcome if r.outcome is not None else -1 for r in report.results])
        fractions = {name: float(np.mean(goals == i)) for i, name in enumerate(GOAL_NAMES)}
        fractions["none"] = float(np.mean(goals < 0))
        tag = f"eta{setting.eta_inv:g}_{setting.select}"
        panels = plot_panels(policy, setting, docs_dir / f"didactic_{tag}.png")
        results["settings"].append(
            {
                **asdict(setting),
                "goal_fractions": fractions,
                "mean_return": report.mean_return,
                "mean_steps": report.mean_steps,
                "p_return_at_s0": panels,
                "figure": f"didactic_{tag}.png",
            }
        )
    plot_learning_curve(policy.run_dir / "metrics.jsonl", docs_dir / "didactic_learning_curve.png")
    results["diagnostics"] = diagnose(policy, states=1000, seed=config.seed)
    plot_energy_over_return(
        {"IRvS": results["diagnostics"]["energy_over_return"]},
        docs_dir / "didactic_energy_over_G.png",
        title="E(s, a_data, G) over G at 4 dataset states (dotted: their data G)",
    )
    return results
