"""Settings every project method shares, measured per method before they become the protocol's defaults.

Each row changes the shared settings (`RoboticConfig.train`) one way, and every project method (IRvS, IBC, BC,
RvS) is trained with it on the selection seeds for the protocol's CPU seconds and scored on the selection episodes
(never the test ones); the return-conditioned methods at each eta_inv of their grid, reported at the one the
protocol's selection rule picks. The rows: the learning-rate schedule (the paper's x0.99 every 100 steps, whatever
the budget, against half a cosine over the CPU-second budget) and the floor on the observations' standard
deviation.

    python -m trainer.experiments.robotic.settings --work WORK --datasets pointmaze-umaze-mixed kitchen-partial

writes docs/results/robotic/settings.json after every cell, so a stopped run keeps what it measured and a rerun
goes on from the cache.
"""

from __future__ import annotations

import argparse
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trainer.config import TrainConfig, merge
from trainer.experiments.core import markdown_table, mean_and_se, save_results
from trainer.experiments.robotic.configuration import (
    PROJECT_ALGOS,
    SELECTION_SEED_BASE,
    DatasetSpec,
    RoboticConfig,
)
from trainer.experiments.robotic.data import generate
from trainer.experiments.robotic.protocol import fit_cached, machine, pick_eta, selection_evaluation

log = logging.getLogger(__name__)

SETTINGS_FILE = "settings.json"
# Selection-only training seeds (the protocol's is 100; the test seeds are 0-2).
SETTINGS_SEEDS = (100, 101)


@dataclass(frozen=True)
class SettingsRow:
    # The table's name for the row.
    name: str
    # Overrides of the shared settings (nested, as `trainer.config.merge` takes them); empty: today's.
    train: dict[str, Any] = field(default_factory=dict)


SETTINGS_ROWS: tuple[SettingsRow, ...] = (
    SettingsRow("step decay (x0.99 / 100 steps)", {"optim": {"lr_schedule": "step"}}),
    SettingsRow("cosine over the budget", {"optim": {"lr_schedule": "cosine"}}),
    SettingsRow(
        "cosine, obs std floor 0.01", {"optim": {"lr_schedule": "cosine"}, "data": {"obs_std_floor": 0.01}}
    ),
)


def cell_config(
    cfg: RoboticConfig, row: SettingsRow, algo: str, dataset: Path, seed: int, kind: str
) -> TrainConfig:
    return merge(cfg.train_config(algo, dataset, seed, kind), row.train)


def run_cell(
    cfg: RoboticConfig, spec: DatasetSpec, path: Path, row: SettingsRow, algo: str, seed: int, work: Path
) -> dict[str, Any]:
    """One method with one row's settings on one selection seed, scored on the selection episodes."""
    train = cell_config(cfg, row, algo, path, seed, spec.kind)
    fit = fit_cached(cfg, spec.name, path, algo, seed, work, train=train)
    grid = cfg.eta_grid.get(algo) or (None,)
    sampler = cfg.inference_for(algo)
    got = {str(eta): selection_evaluation(fit, eta, cfg, work, sampler=sampler)["returns"] for eta in grid}
    stats = {eta: mean_and_se(r) for eta, r in got.items()}
    means = {eta: m for eta, (m, _) in stats.items()}
    errors = {eta: se for eta, (_, se) in stats.items()}
    eta = None if grid == (None,) else pick_eta(grid, means, errors, cfg.selection_rule)
    return {
        "dataset": spec.name,
        "row": row.name,
        "algo": algo,
        "seed": seed,
        "steps": fit["steps"],
        "eta_inv": eta,
        "selection_return": means[str(eta)],
        "selection_se": errors[str(eta)],
        "selection_returns": means,
    }


def run_settings(
    cfg: RoboticConfig,
    datasets: list[tuple[DatasetSpec, Path]],
    work: Path,
    *,
    seeds: tuple[int, ...] = SETTINGS_SEEDS,
    algos: tuple[str, ...] = PROJECT_ALGOS,
    command: str = "",
    on_cell: Any = None,
) -> dict[str, Any]:
    out: dict[str, Any] = {
        "command": command,
        "machine": machine(),
        "budget_cpu_seconds": cfg.cpu_seconds,
        "selection_episodes": cfg.selection_episodes,
        "selection_env_seeds": [SELECTION_SEED_BASE, SELECTION_SEED_BASE + cfg.selection_episodes - 1],
        "seeds": list(seeds),
        # Written after every cell: a stopped run's file says how far it got.
        "planned_cells": len(seeds) * len(datasets) * len(algos) * len(SETTINGS_ROWS),
        "complete": False,
        "cells": [],
    }
    for seed in seeds:  # a stopped run has every row of the first seed
        for spec, path in datasets:
            for algo in algos:
                for row in SETTINGS_ROWS:
                    out["cells"].append(run_cell(cfg, spec, path, row, algo, seed, work))
                    out["complete"] = len(out["cells"]) == out["planned_cells"]
                    done = out["cells"][-1]
                    log.info(
                        "settings %s %s %s seed %d: %.3f",
                        spec.name,
                        algo,
                        row.name,
                        seed,
                        done["selection_return"],
                    )
                    if on_cell is not None:
                        on_cell(out)
    return out


def settings_table(results: dict[str, Any]) -> list[str]:
    """Mean selection return over the seeds measured, per dataset, method and row (markdown lines)."""
    cells: dict[tuple[str, str, str], list[float]] = {}
    for c in results["cells"]:
        cells.setdefault((c["dataset"], c["algo"], c["row"]), []).append(c["selection_return"])
    rows_names = [r.name for r in SETTINGS_ROWS]
    table = []
    for dataset, algo in dict.fromkeys((d, a) for d, a, _ in cells):
        values = []
        for name in rows_names:
            got = cells.get((dataset, algo, name))
            values.append("-" if not got else f"{sum(got) / len(got):.2f} (n={len(got)})")
        table.append([dataset, algo, *values])
    return markdown_table(["dataset", "method", *rows_names], table)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, default=Path("runs/robotic"), help="the protocol's cache")
    parser.add_argument("--docs", type=Path, default=Path("docs/results"), help="where robotic/ goes")
    parser.add_argument("--datasets", nargs="+", default=["pointmaze-umaze-mixed", "pointmaze-medium-mixed"])
    parser.add_argument("--seeds", nargs="+", type=int, default=list(SETTINGS_SEEDS))
    parser.add_argument("--algos", nargs="+", default=list(PROJECT_ALGOS), choices=PROJECT_ALGOS)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    cfg = RoboticConfig()
    specs = {spec.name: spec for spec in cfg.datasets}
    unknown = [name for name in args.datasets if name not in specs]
    if unknown:
        parser.error(f"unknown dataset(s) {', '.join(unknown)}; choose from {', '.join(specs)}")
    datasets = [(specs[name], generate(specs[name], args.work / "data")[0]) for name in args.datasets]
    command = "python -m trainer.experiments.robotic.settings --datasets " + " ".join(args.datasets)
    command += " --seeds " + " ".join(map(str, args.seeds))
    out_file = args.docs / "robotic" / SETTINGS_FILE

    def write(results: dict[str, Any]) -> None:
        save_results(out_file, results)

    results = run_settings(
        cfg,
        datasets,
        args.work,
        seeds=tuple(args.seeds),
        algos=tuple(args.algos),
        command=command,
        on_cell=write,
    )
    write(results)
    print("\n".join(settings_table(results)))
    print(f"wrote {out_file}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
