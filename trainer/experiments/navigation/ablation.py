"""The ablation of the navigation protocol's IRvS defaults (`trainer reproduce navigation --experiments ablation`):
one change to the cpu preset per row, judged on the selection episodes; it uses the protocol, the protocol never
uses it."""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clients.envs import LEFTMOST_GOAL
from trainer.datagen.leftmost import LeftmostSpec
from trainer.diagnostics import dataset_sample, energy_over_return, plot_energy_over_return, return_agreement
from trainer.evaluate import evaluate
from trainer.experiments.core import fit_seconds, machine, save_results
from trainer.experiments.navigation.configuration import ABLATION, SELECTION_EPISODE_SEED, NavigationConfig
from trainer.experiments.navigation.protocol import Navigation
from trainer.run import TrainedPolicy

log = logging.getLogger(__name__)

# Each row changes one setting of the cpu preset (trainer/config.py). Rows are judged on the selection episodes only
# (episode seeds from 2,000,000; never the test episodes), on training seed ABLATION_SEEDS. To fit a 2-core CPU, most
# rows are trained at a quarter of the protocol's steps (ABLATION_STEPS) and compared with the default at the same
# budget; the "full budget" rows train the protocol's steps, and "default, full budget" is the reported seed-0 run
# itself.
ABLATION_SEEDS = (0,)
ABLATION_STEPS = 800
FULL_BUDGET = -1


@dataclass(frozen=True)
class AblationRow:
    name: str
    what: str
    ebm: dict[str, Any] = field(default_factory=dict)
    network: dict[str, Any] = field(default_factory=dict)
    optim: dict[str, Any] = field(default_factory=dict)
    # Gradient steps: None for ABLATION_STEPS, FULL_BUDGET for the protocol's.
    steps: int | None = None
    # Inference overrides (evaluation only: the row shares the default's trained runs).
    inference: dict[str, Any] = field(default_factory=dict)


ABLATION_ROWS: tuple[AblationRow, ...] = (
    AblationRow("default", "the cpu preset: no spectral norm, no gradient penalty"),
    AblationRow("spectral norm", "spectral norm on every dense layer", network={"spectral_norm": True}),
    AblationRow(
        "penalty over a and G, negatives",
        "the old default: penalty weight 1, margin 1, norm over a and G, counter-examples only",
        ebm={"grad_penalty_weight": 1.0, "grad_penalty_coords": "all", "grad_penalty_samples": "negatives"},
    ),
    AblationRow(
        "penalty over a (IBC)",
        "IBC's penalty: weight 1, margin 1, norm over the action only, positives and counter-examples",
        ebm={"grad_penalty_weight": 1.0, "grad_penalty_coords": "action", "grad_penalty_samples": "all"},
    ),
    AblationRow(
        "counter-example chains 20 steps",
        "counter-examples from 20-step Langevin chains instead of 10",
        ebm={"train_sampler": {"steps": 20}},
    ),
    AblationRow(
        "lr decay to 0.2x, full budget",
        "learning rate x0.95 every 100 steps (x0.19 by the end) instead of x0.99 (x0.72), the protocol's steps",
        optim={"lr_decay": 0.95},
        steps=FULL_BUDGET,
    ),
    AblationRow(
        "inference 20x16",
        "inference: 20 Langevin steps x 16 chains (same runs as default)",
        inference={"steps": 20, "num_samples": 16},
    ),
    AblationRow(
        "inference 100x64",
        "inference: 100 Langevin steps x 64 chains (same runs as default)",
        inference={"steps": 100, "num_samples": 64},
    ),
    AblationRow("default, full budget", "the reported run: 4x the ablation's steps", steps=FULL_BUDGET),
)


def ablation_config(config: NavigationConfig, row: AblationRow) -> NavigationConfig:
    return dataclasses.replace(
        config,
        ebm_overrides=dict(row.ebm),
        network_overrides=dict(row.network),
        optim_overrides=dict(row.optim),
        steps=config.steps if row.steps == FULL_BUDGET else (row.steps or ABLATION_STEPS),
        seeds=ABLATION_SEEDS,
        selection_seed=None,
        experiments=(ABLATION,),
    )


def run_ablation(
    work: Path, docs_dir: Path, config: NavigationConfig, *, command: str = "", progress: bool = False
) -> dict[str, Any]:
    """Every ablation row on the D=2 dataset (independent goals, the dimension experiment's D=2): success per
    eta_inv of the grid on the selection episodes, the best of them, the model's G against the data's G, and the
    last logged training diagnostics. Writes `docs_dir/ablation.json` and the energy-over-G figure."""
    spec = LeftmostSpec(dim=2)
    started = time.perf_counter()
    navs = [Navigation(work, ablation_config(config, row), progress=progress) for row in ABLATION_ROWS]
    needed = [nav.run_config(spec, "irvs", seed) for nav in navs for seed in ABLATION_SEEDS]
    with navs[0].clock.phase("train"):
        navs[0].sweep.train(needed)
    rows, curves = [], {}
    sample = None
    for nav, row in zip(navs, ABLATION_ROWS, strict=True):
        name, what, inference = row.name, row.what, row.inference
        per_seed = []
        for seed in ABLATION_SEEDS:
            policy = nav.policy(spec, "irvs", seed)
            if sample is None:
                sample = dataset_sample(policy, 1000, seed=0)
            with nav.clock.phase("select"):
                scores = {
                    f"{eta:g}": nav.success(
                        policy,
                        episodes=config.selection_episodes,
                        seed=SELECTION_EPISODE_SEED,
                        radius=spec.goal_radius,
                        eta_inv=eta,
                    )["success"]
                    if not inference
                    else _success_with(nav, policy, config, spec, eta, inference)
                    for eta in config.eta_grid
                }
            metrics = _last_metrics(policy.run_dir)
            per_seed.append(
                {
                    "seed": seed,
                    "scores": scores,
                    "return_agreement": return_agreement(policy, sample, seed=0),
                    "metrics": metrics,
                    "fit_seconds": fit_seconds(policy.run_dir),
                }
            )
            if seed == ABLATION_SEEDS[0] and not inference:
                curves[name] = energy_over_return(policy, sample)
        mean_scores = {k: float(np.mean([s["scores"][k] for s in per_seed])) for k in per_seed[0]["scores"]}
        best = max(mean_scores, key=lambda k: (mean_scores[k], -float(k)))
        rows.append(
            {
                "name": name,
                "what": what,
                "per_seed": per_seed,
                "mean_scores": mean_scores,
                "best_eta_inv": float(best),
                "best": mean_scores[best],
                "best_std": float(np.std([s["scores"][best] for s in per_seed])),
                "correlation": float(np.mean([s["return_agreement"]["correlation"] for s in per_seed])),
            }
        )
        log.info("ablation %s: best %.3f at eta_inv %s", name, mean_scores[best], best)
    plot_energy_over_return(
        curves,
        docs_dir / "energy_over_G.png",
        title=f"E over G at the data action, D=2, seed {ABLATION_SEEDS[0]}, 4 dataset states (dotted: their data G)",
    )
    out = {
        "experiment": "ablation",
        "command": command,
        "config": asdict(config),
        "seeds": list(ABLATION_SEEDS),
        "dataset": spec.dataset_id(),
        "rows": rows,
        "energy_over_G": curves,
        "timings": {"total": time.perf_counter() - started},
        "cpu_timings": {k: sum(n.clock.cpu.get(k, 0.0) for n in navs) for k in ("train", "select")},
        "machine": machine(),
    }
    save_results(docs_dir / "ablation.json", out)
    return out


def _success_with(
    nav: Navigation,
    policy: TrainedPolicy,
    config: NavigationConfig,
    spec: LeftmostSpec,
    eta: float,
    inference: dict,
) -> float:
    """Selection success with other inference settings (the evaluation cache is keyed by them too)."""
    cache = policy.run_dir / "evaluations.json"
    stored = json.loads(cache.read_text()) if cache.is_file() else {}
    key = f"episodes={config.selection_episodes} seed={SELECTION_EPISODE_SEED} radius={spec.goal_radius:g} eta_inv={eta} inference={sorted(inference.items())}"
    if key not in stored:
        report = evaluate(
            policy,
            env_id=LEFTMOST_GOAL,
            episodes=config.selection_episodes,
            seed=SELECTION_EPISODE_SEED,
            parallel=config.selection_episodes,
            progress=False,
            reset_options={"goal_radius": spec.goal_radius},
            eta_inv=eta,
            **inference,
        )
        stored[key] = report.success_rate
        save_results(cache, stored)
    return float(stored[key])


def _last_metrics(run_dir: Path) -> dict[str, float]:
    """The mean of the last 5 logged training metric lines (loss, ||dE/dy||, energy range, ...)."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        return {}
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()][-5:]
    keys = [k for k in lines[-1] if isinstance(lines[-1][k], (int, float)) and k != "step"]
    return {k: float(np.mean([line.get(k, np.nan) for line in lines])) for k in keys}
