"""The ablation of IRvS's settings in the robotic protocol: which setting holds IRvS back at the protocol's CPU
budget.

Every row is IRvS on the protocol's selection seed with one change to the settings every project method shares
(`RoboticConfig.train`), trained for the protocol's CPU seconds (so a costlier setting gets fewer steps) and scored
by mean return on the protocol's selection episodes (never the test ones) at each eta_inv of the row. Rows with
only inference changes reuse the fit of the row with the same training settings. `trainer reproduce robotic
--ablation` writes `docs/results/robotic/ablation.json`; the robotic page renders it (`ablation_section`).
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trainer.config import TrainConfig, merge
from trainer.experiments.core import markdown_table, mean_and_se, relative_path
from trainer.experiments.robotic.configuration import SELECTION_SEED_BASE, DatasetSpec, RoboticConfig
from trainer.experiments.robotic.protocol import fit_cached, machine, selection_evaluation

log = logging.getLogger(__name__)

# The tilt a row is scored at (a row may name others): 3, the protocol's pick for IRvS on PointMaze so far (its
# selection scores at 1, 3 and 10 lay within 7 of each other, at 0 less than half). One tilt keeps a row's
# rollouts (each costs about half of a training budget) affordable on a shared CPU.
ABLATION_ETAS = (3.0,)


@dataclass(frozen=True)
class AblationRow:
    # The table's name for the row and what it changes, in words.
    name: str
    what: str
    # Overrides of the shared settings (nested, as `trainer.config.merge` takes them); empty: the shared ones.
    train: dict[str, Any] = field(default_factory=dict)
    # Inference settings at evaluation only (SamplerSpec fields).
    sampler: dict[str, Any] = field(default_factory=dict)
    # The eta_inv values the row is scored at.
    etas: tuple[float, ...] = ABLATION_ETAS


# In the order they run (the cheapest and most telling first), so a stopped run has the important rows.
ABLATION_ROWS: tuple[AblationRow, ...] = (
    AblationRow(
        "shared settings",
        "the settings every project method shares (128x2 net, batch 128, 8 counter-examples from 10-step "
        "chains, inference 32 chains x 20 steps, G min-max scaled)",
    ),
    AblationRow(
        "percentile return scaling",
        "G's 2nd and 98th percentiles map to -1 and 1 (the shared settings: min and max), G beyond them clipped",
        train={"data": {"return_scaling": "percentile"}},
    ),
    AblationRow(
        "percentile return scaling, 64 inference chains",
        "G scaled by percentiles (the row above) and 64 inference chains, the paper's count (the shared "
        "settings: 32); same fit as the row above",
        train={"data": {"return_scaling": "percentile"}},
        sampler={"num_samples": 64},
    ),
    AblationRow(
        "3-step counter-example chains",
        "counter-examples from 3-step Langevin chains (cheaper steps: more of them in the budget)",
        train={"ebm": {"train_sampler": {"steps": 3}}},
    ),
    AblationRow(
        "uniform counter-examples",
        "32 counter-examples drawn uniformly in the box, no Langevin (IBC's derivative-free counter-examples)",
        train={"ebm": {"num_counter_examples": 32, "train_sampler": {"steps": 0}}},
    ),
    AblationRow("lr 3e-3", "Adam learning rate 0.003 (decay as shared)", train={"optim": {"lr": 3e-3}}),
    AblationRow(
        "inference 50 steps",
        "inference chains of 50 Langevin steps (same fit as the shared settings)",
        sampler={"steps": 50},
    ),
    AblationRow("256x2 net", "a 256-wide energy net (costlier steps)", train={"network": {"width": 256}}),
    AblationRow(
        "cumulative return",
        "G = the return-to-go summed, not averaged over the remaining steps",
        train={"data": {"return_definition": "cumulative"}},
    ),
    AblationRow(
        "weight average",
        "the model is the moving average of the weights (decay 0.998, about the last 500 steps), not the last "
        "step's weights",
        train={"optim": {"ema_decay": 0.998}},
    ),
    AblationRow(
        "counter-examples at the positive's G",
        "4 of the 8 counter-examples keep the positive's G and move only the action (the shared settings: all 8 "
        "move a and G from uniform starts)",
        train={"ebm": {"conditional_counter_examples": 4}},
    ),
    AblationRow(
        "inference 128 chains",
        "128 inference chains (same fit as the shared settings)",
        sampler={"num_samples": 128},
    ),
)


def row_config(cfg: RoboticConfig, row: AblationRow, dataset: Path) -> TrainConfig:
    """IRvS on the selection seed: the shared settings with the row's change."""
    return merge(cfg.shared_config("irvs", dataset, cfg.selection_seed), row.train)


def run_row(cfg: RoboticConfig, spec: DatasetSpec, dataset: Path, row: AblationRow, work: Path) -> dict:
    """Fit (or find) one row's run and score it on the selection episodes at each of its eta_inv values."""
    train = row_config(cfg, row, dataset)
    fit = fit_cached(cfg, spec.name, dataset, "irvs", cfg.selection_seed, work, train=train)
    scores, errors, cpu = {}, {}, 0.0
    for eta in row.etas:
        got = selection_evaluation(fit, eta, cfg, work, sampler=row.sampler)
        # Standard error over the selection episodes (one training seed: seed-to-seed spread is not in it).
        scores[f"{eta:g}"], errors[f"{eta:g}"] = mean_and_se(got["returns"])
        cpu += got["eval_cpu_seconds"]
    best = max(scores, key=lambda k: scores[k])  # ties: the first listed
    return {
        "dataset": spec.name,
        "name": row.name,
        "what": row.what,
        "train": row.train,
        "sampler": row.sampler,
        # The row whose training and inference settings are the protocol's IRvS settings
        # (RoboticConfig.method_train and method_inference).
        "is_protocol": train.to_dict()
        == cfg.train_config("irvs", dataset, cfg.selection_seed, spec.kind).to_dict()
        and row.sampler == (cfg.inference_for("irvs") or {}),
        "steps": fit["steps"],
        "samples": fit["samples"],
        "budget_cpu_seconds": cfg.cpu_seconds,
        "final_metrics": fit.get("final_metrics", {}),
        "selection_returns": scores,
        "selection_se": errors,
        "best_eta_inv": float(best),
        "best_return": scores[best],
        "best_se": errors[best],
        "eval_cpu_seconds": cpu,
        "run_dir": relative_path(fit["run_dir"], work),
    }


def run_ablation(
    cfg: RoboticConfig,
    datasets: list[tuple[DatasetSpec, Path]],
    work: Path,
    *,
    rows: tuple[AblationRow, ...] = ABLATION_ROWS,
    command: str = "",
    on_row: Any = None,
) -> dict[str, Any]:
    """Every row on every dataset, in order; `on_row(results)` after each (so a stopped run keeps its rows)."""
    started = time.perf_counter()
    out: dict[str, Any] = {
        "command": command,
        "machine": machine(),
        "load_average": [],
        "selection_seed": cfg.selection_seed,
        "selection_episodes": cfg.selection_episodes,
        "selection_env_seeds": [SELECTION_SEED_BASE, SELECTION_SEED_BASE + cfg.selection_episodes - 1],
        "budget_cpu_seconds": cfg.cpu_seconds,
        "planned": [row.name for row in rows],
        "rows": [],
    }
    for spec, path in datasets:
        for row in rows:
            out["rows"].append(run_row(cfg, spec, path, row, work))
            out["load_average"].append([round(x, 2) for x in os.getloadavg()])
            out["wall_seconds"] = time.perf_counter() - started
            done = out["rows"][-1]
            log.info("ablation %s %s: %.2f at eta_inv %g", spec.name, row.name, done["best_return"],
                     done["best_eta_inv"])  # fmt: skip
            if on_row is not None:
                on_row(out)
    return out


def ablation_section(ablation: dict[str, Any] | None, protocol_cpu_seconds: float | None = None) -> list[str]:
    """The robotic page's ablation section (markdown lines); a pointer to the command when not run yet.
    `protocol_cpu_seconds`: the budget of the page's comparison, which the ablation's is said against."""
    lines = ["## Ablation of the IRvS settings (selection seed, selection episodes)", ""]
    if ablation is None or not ablation["rows"]:
        return [*lines, "Not run yet (`trainer reproduce robotic --ablation`).", ""]
    etas = sorted({float(k) for r in ablation["rows"] for k in r["selection_returns"]})
    header = ["dataset", "row", "what it changes", "steps", *[f"eta_inv={e:g}" for e in etas]]
    header += ["best (± SE over episodes)", "InfoNCE / positive lowest (last 50 steps)"]
    table = []
    for r in ablation["rows"]:
        m = r["final_metrics"]
        cells = [r["selection_returns"].get(f"{e:g}") for e in etas]
        name = f"**{r['name']}** (the protocol's IRvS settings)" if r["is_protocol"] else r["name"]
        table.append(
            [r["dataset"], name, r["what"], r["steps"]]
            + ["-" if c is None else f"{c:.1f}" for c in cells]
            + [f"{r['best_return']:.1f} ± {r['best_se']:.1f} (eta_inv {r['best_eta_inv']:g})"]
            + [f"{m['infonce']:.3f} / {m['pos_is_lowest']:.2f}" if "infonce" in m else "-"]
        )
    loads = ablation["load_average"]
    budget = ablation["budget_cpu_seconds"]
    if protocol_cpu_seconds is None or budget == protocol_cpu_seconds:
        against = "the protocol's budget: a costlier setting gets fewer steps"
    else:
        against = (
            f"{budget / protocol_cpu_seconds:.2g}x the budget of this page's comparison, {protocol_cpu_seconds:g} "
            "CPU seconds; a costlier setting gets fewer steps"
        )
    done = {r["name"] for r in ablation["rows"]}
    missing = [name for name in ablation.get("planned", []) if name not in done]
    lines += [
        f"Produced by `{ablation['command']}` (machine: {ablation['machine']}; 1-minute load average "
        f"{min(x[0] for x in loads):.1f} to {max(x[0] for x in loads):.1f} while it ran). Each row is IRvS on the "
        f"selection seed ({ablation['selection_seed']}) with one change to the shared settings, trained for "
        f"{budget:g} CPU seconds ({against}) and scored by mean return over the {ablation['selection_episodes']} selection episodes (env "
        f"seeds {ablation['selection_env_seeds'][0]}+, never the test episodes) at each eta_inv; - is a tilt the "
        "row was not scored at. The standard error is over episodes of one training run, so it leaves out the "
        "seed-to-seed spread. The inference rows score the shared settings' fit (the same steps).",
        "",
        *markdown_table(header, table),
        "",
    ]
    if missing:
        lines += [
            f"Rows not run yet (the same command runs them, reusing the rows above): {', '.join(missing)}.",
            "",
        ]
    return lines
