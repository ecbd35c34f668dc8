"""The ablation of IRvS's settings in the robotic protocol: which setting holds IRvS back at the protocol's CPU
budget.

Every row is IRvS (or the method it names) with one change, trained on selection-only training seeds for the
protocol's CPU seconds (so a costlier setting gets fewer steps; a row may ask for a multiple of the budget, to
see where the curve flattens) and scored by mean return on the protocol's selection episodes (never the test
ones) at each eta_inv of the row.
Rows with only inference changes score the fit of the row with the same training settings. A set of rows
(`ABLATION_SETS`) says what its rows change (the settings every project method shares, or IRvS's own protocol
settings), on which datasets and seeds; `trainer reproduce robotic --ablation [--ablation-set NAME]` writes its
JSON under `docs/results/robotic/` (the shared set: `ablation.json`, which the robotic page renders with
`ablation_section`). The (row, seed) cells run as one task graph over `--jobs` processes, each fit once.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from trainer.config import TrainConfig, merge
from trainer.datagen.pointmaze import MAZES
from trainer.experiments.core import Task, markdown_table, mean_and_se, relative_path, run_graph
from trainer.experiments.robotic.ablation_rows import ABLATION_SETS, AblationRow, AblationSet
from trainer.experiments.robotic.configuration import LABELS, SELECTION_SEED_BASE, DatasetSpec, RoboticConfig
from trainer.experiments.robotic.maze_paths import (
    PINNED_RADIUS,
    PINNED_STEPS,
    Maze,
    episode_outcomes,
    load_maze,
    outcome_counts,
    plot_paths,
)
from trainer.experiments.robotic.protocol import fit_cached, machine, selection_evaluation

log = logging.getLogger(__name__)


def row_config(
    cfg: RoboticConfig,
    row: AblationRow,
    dataset: Path,
    seed: int | None = None,
    base: str = "shared",
    kind: str | None = None,
) -> TrainConfig:
    """The row's method (IRvS unless it names another) on a selection seed (default: the protocol's): the base
    settings with the row's change."""
    seed = cfg.selection_seed if seed is None else seed
    if base == "protocol":
        return merge(cfg.train_config(row.algo, dataset, seed, kind), row.train)
    return merge(cfg.shared_config(row.algo, dataset, seed), row.train)


def row_sampler(cfg: RoboticConfig, row: AblationRow, base: str = "shared") -> dict[str, Any]:
    """The inference settings a row is scored with: the base's with the row's over them."""
    own = (cfg.inference_for(row.algo) or {}) if base == "protocol" else {}
    return {**own, **row.sampler}


def row_fit(
    cfg: RoboticConfig, spec: DatasetSpec, dataset: Path, row: AblationRow, work: Path, seed: int, base: str
) -> dict[str, Any]:
    """Fit (or find) a row's run on one seed, for the row's multiple of the protocol's budget."""
    unsaved = sorted(set(row.fractions) - set(cfg.curve_fractions))
    if unsaved:
        raise ValueError(
            f"row {row.name!r} scores fractions {unsaved} that fits do not save (the protocol's curve fractions: "
            f"{list(cfg.curve_fractions)})"
        )
    train = row_config(cfg, row, dataset, seed, base, spec.kind)
    budget = replace(cfg, cpu_seconds=cfg.cpu_seconds * row.budget)
    return fit_cached(budget, spec.name, dataset, row.algo, seed, work, train=train)


def run_row(
    cfg: RoboticConfig,
    spec: DatasetSpec,
    dataset: Path,
    row: AblationRow,
    work: Path,
    *,
    seed: int | None = None,
    base: str = "shared",
    paths: bool = False,
) -> dict:
    """Fit (or find) one row's run on one seed and score it on the selection episodes at each of its eta_inv
    values (and its earlier saved fractions, when it names some)."""
    seed = cfg.selection_seed if seed is None else seed
    fit = row_fit(cfg, spec, dataset, row, work, seed, base)
    sampler = row_sampler(cfg, row, base)
    cpu = 0.0

    outcomes: dict[str, dict[str, int]] = {}
    maze = episode_maze(spec, cfg) if paths and spec.kind == "pointmaze" else None

    def scored(fraction: float) -> tuple[dict[str, float], dict[str, float], dict[str, list[float]]]:
        nonlocal cpu
        scores, errors, returns = {}, {}, {}
        for eta in row.etas:
            got = selection_evaluation(fit, eta, cfg, work, sampler=sampler, fraction=fraction, paths=paths)
            # Standard error over the selection episodes (one training run: seed-to-seed spread is not in it).
            scores[f"{eta:g}"], errors[f"{eta:g}"] = mean_and_se(got["returns"])
            returns[f"{eta:g}"] = got["returns"]
            cpu += got["eval_cpu_seconds"]
            if maze is not None and fraction == 1.0:
                outcomes[f"{eta:g}"] = outcome_counts(episode_outcomes(got, maze))
        return scores, errors, returns

    scores, errors, returns = scored(1.0)
    points = []
    for point in fit["points"]:
        if point["fraction"] in row.fractions:
            at, at_se, _ = scored(point["fraction"])
            points.append({**point, "selection_returns": at, "selection_se": at_se})
    best = max(scores, key=lambda k: scores[k])  # ties: the first listed
    train = row_config(cfg, row, dataset, seed, base, spec.kind)
    return {
        "dataset": spec.name,
        "name": row.name,
        "algo": row.algo,
        "what": row.what,
        "train": row.train,
        "sampler": row.sampler,
        "seed": seed,
        "budget": row.budget,
        # The row whose training and inference settings are the protocol's settings of its method
        # (RoboticConfig.method_train and method_inference) at the protocol's budget.
        "is_protocol": train.to_dict() == cfg.train_config(row.algo, dataset, seed, spec.kind).to_dict()
        and sampler == (cfg.inference_for(row.algo) or {})
        and row.budget == 1.0,
        "steps": fit["steps"],
        "samples": fit["samples"],
        "budget_cpu_seconds": fit["budget_cpu_seconds"],
        "final_metrics": fit.get("final_metrics", {}),
        "selection_returns": scores,
        "selection_se": errors,
        "episode_returns": returns,
        # What the episodes did (a set that keeps paths, on PointMaze), per eta_inv.
        "outcomes": outcomes,
        "points": points,
        "best_eta_inv": float(best),
        "best_return": scores[best],
        "best_se": errors[best],
        "eval_cpu_seconds": cpu,
        "run_dir": relative_path(fit["run_dir"], work),
    }


def _cell(
    cfg: RoboticConfig,
    spec: DatasetSpec,
    dataset: Path,
    row: AblationRow,
    work: Path,
    seed: int,
    base: str,
    paths: bool,
) -> dict:
    """`run_row` as a task (positional arguments)."""
    return run_row(cfg, spec, dataset, row, work, seed=seed, base=base, paths=paths)


def run_ablation(
    cfg: RoboticConfig,
    datasets: list[tuple[DatasetSpec, Path]],
    work: Path,
    *,
    rows: tuple[AblationRow, ...] | None = None,
    ablation: AblationSet | None = None,
    command: str = "",
    on_row: Any = None,
) -> dict[str, Any]:
    """Every row of `ablation` (default: the shared set; `rows` replaces its rows) on every dataset and seed,
    `cfg.jobs` at a time; `on_row(results)` after each cell (so a stopped run keeps what it measured). The cells
    of one fit run one after another (the first trains it, the others find it), the results in the rows' order."""
    ablation = ablation or ABLATION_SETS["shared"]
    rows = ablation.rows if rows is None else rows
    seeds = ablation.seeds or (cfg.selection_seed,)
    started = time.perf_counter()
    out: dict[str, Any] = {
        "command": command,
        "machine": machine(),
        "what": ablation.what,
        "base": ablation.base,
        "load_average": [],
        "selection_seed": cfg.selection_seed,
        "seeds": list(seeds),
        "selection_episodes": cfg.selection_episodes,
        "selection_env_seeds": [SELECTION_SEED_BASE, SELECTION_SEED_BASE + cfg.selection_episodes - 1],
        "budget_cpu_seconds": cfg.cpu_seconds,
        "planned": [row.name for row in rows],
        "rows": [],
    }
    plan = [(spec, path, row, seed) for spec, path in datasets for row in rows for seed in row.seeds or seeds]
    done: dict[int, dict[str, Any]] = {}
    # Cells that share a fit (same dataset, seed, budget and training settings) run in a chain, in plan order.
    chains: dict[str, list[int]] = {}
    for index, (spec, path, row, seed) in enumerate(plan):
        train = row_config(cfg, row, path, seed, ablation.base, spec.kind).to_dict()
        chains.setdefault(json.dumps([spec.name, seed, row.budget, train], sort_keys=True), []).append(index)
    after = {chain[i]: chain[i + 1] for chain in chains.values() for i in range(len(chain) - 1)}

    def task(index: int) -> Task:
        spec, path, row, seed = plan[index]
        args = (cfg, spec, path, row, work, seed, ablation.base, ablation.paths)
        return Task(_cell, args, lambda got: finished(index, got))

    def finished(index: int, got: dict[str, Any]) -> list[Task]:
        done[index] = got
        out["rows"] = [done[i] for i in sorted(done)]
        out["load_average"].append([round(x, 2) for x in os.getloadavg()])
        out["wall_seconds"] = time.perf_counter() - started
        log.info(
            "ablation %s %s seed %d: %.2f at eta_inv %g",
            *(got[key] for key in ("dataset", "name", "seed", "best_return", "best_eta_inv")),
        )
        if on_row is not None:
            on_row(out)
        return [task(after[index])] if index in after else []

    heads = sorted(chain[0] for chain in chains.values())
    run_graph([task(index) for index in heads], cfg.jobs)
    return out


def episode_maze(spec: DatasetSpec, cfg: RoboticConfig) -> Maze:
    """The maze of a PointMaze dataset and the goals of the selection episodes."""
    return load_maze(MAZES[spec.maze], SELECTION_SEED_BASE, cfg.selection_episodes)


def plot_set_paths(
    cfg: RoboticConfig,
    datasets: list[tuple[DatasetSpec, Path]],
    work: Path,
    ablation: AblationSet,
    folder: Path,
) -> list[Path]:
    """For each of the set's plotted rows and PointMaze datasets, one PNG of the selection episodes' paths with a
    panel per seed, at the row's first eta_inv: `<folder>/<dataset>-<row>-paths.png`."""
    written = []
    for spec, path in datasets:
        if spec.kind != "pointmaze":
            continue
        maze = episode_maze(spec, cfg)
        for row in (r for r in ablation.rows if r.name in ablation.plots):
            eta, panels = row.etas[0], []
            for seed in row.seeds or ablation.seeds or (cfg.selection_seed,):
                fit = row_fit(cfg, spec, path, row, work, seed, ablation.base)
                sampler = row_sampler(cfg, row, ablation.base)
                got = selection_evaluation(fit, eta, cfg, work, sampler=sampler, paths=True)
                panels.append((f"seed {seed}: return {got['mean_return']:.0f}", got))
            slug = "-".join(row.name.lower().replace(",", " ").split())
            written.append(plot_paths(panels, maze, folder / f"{spec.name}-{slug}-paths.png"))
    return written


def grouped(ablation: dict[str, Any]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """The cells of each (dataset, row), in the rows' order."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for cell in ablation["rows"]:
        groups.setdefault((cell["dataset"], cell["name"]), []).append(cell)
    return groups


def row_summary(cells: list[dict[str, Any]]) -> dict[str, Any]:
    """A row over its seeds: per eta_inv the mean of the seeds' selection returns and its standard error (over
    the seeds; with one seed, over its episodes), the best eta_inv, and the seeds' returns there."""
    etas = list(dict.fromkeys(k for c in cells for k in c["selection_returns"]))
    means, errors = {}, {}
    for eta in etas:
        values = [c["selection_returns"][eta] for c in cells if eta in c["selection_returns"]]
        means[eta], errors[eta] = mean_and_se(values)
        if len(values) == 1:
            errors[eta] = next(c["selection_se"][eta] for c in cells if eta in c["selection_se"])
    best = max(etas, key=lambda k: means[k])  # ties: the first listed
    return {
        # An ablation JSON from before rows had several seeds has none per cell (its one seed is the set's).
        "seeds": [c.get("seed") for c in cells],
        "selection_returns": means,
        "selection_se": errors,
        "best_eta_inv": float(best),
        "best_return": means[best],
        "best_se": errors[best],
        "per_seed": [c["selection_returns"].get(best) for c in cells],
        "steps": sum(c["steps"] for c in cells) / len(cells),
    }


def ablation_section(ablation: dict[str, Any] | None, protocol_cpu_seconds: float | None = None) -> list[str]:
    """The robotic page's ablation section (markdown lines); a pointer to the command when not run yet.
    `protocol_cpu_seconds`: the budget of the page's comparison, which the ablation's is said against."""
    seeds = (ablation or {}).get("seeds") or [(ablation or {}).get("selection_seed")]
    kind = "selection seed" if len(seeds) == 1 else "selection-only seeds"
    lines = [f"## Ablation of the IRvS settings ({kind}, selection episodes)", ""]
    if ablation is None or not ablation["rows"]:
        return [*lines, "Not run yet (`trainer reproduce robotic --ablation`).", ""]
    budget = ablation["budget_cpu_seconds"]
    if protocol_cpu_seconds is None or budget == protocol_cpu_seconds:
        against = "the protocol's budget: a costlier setting gets fewer steps"
    else:
        against = (
            f"{budget / protocol_cpu_seconds:.2g}x the budget of this page's comparison, {protocol_cpu_seconds:g} "
            "CPU seconds; a costlier setting gets fewer steps"
        )
    which = (
        f"the selection seed ({seeds[0]})"
        if len(seeds) == 1
        else f"selection-only training seeds {', '.join(map(str, seeds))}"
    )
    spread = (
        "The standard error is over episodes of one training run, so it leaves out the seed-to-seed spread."
        if len(seeds) == 1
        else "A row's value is the mean over its seeds of each seed's mean over the episodes, ± the standard error "
        "over the seeds; the seeds' own values are listed at the best eta_inv."
    )
    done = {r["name"] for r in ablation["rows"]}
    missing = [name for name in ablation.get("planned", []) if name not in done]
    loads = ablation["load_average"]
    lines += [
        f"Produced by `{ablation['command']}` (machine: {ablation['machine']}; 1-minute load average "
        f"{min(x[0] for x in loads):.1f} to {max(x[0] for x in loads):.1f} while it ran). Each row is IRvS (or the method it names) on "
        f"{which} with one change to the "
        f"{'protocol' if ablation.get('base') == 'protocol' else 'shared'} settings, trained for {budget:g} CPU "
        f"seconds ({against}) and scored by mean return over the {ablation['selection_episodes']} selection "
        f"episodes (env seeds {ablation['selection_env_seeds'][0]}+, never the test episodes) at each eta_inv; - "
        f"is a tilt the row was not scored at. {spread} The inference rows score the fit of the row with their "
        "training settings (the same steps).",
        "",
        *ablation_table(ablation),
        "",
    ]
    lines += budget_table(ablation)
    lines += outcomes_table(ablation)
    if missing:
        lines += [
            f"Rows not run yet (the same command runs them, reusing the rows above): {', '.join(missing)}.",
            "",
        ]
    return lines


def ablation_table(ablation: dict[str, Any]) -> list[str]:
    """One line per (dataset, row): its returns per eta_inv over its seeds, the best, the fit's last metrics."""
    groups = grouped(ablation)
    etas = sorted({float(k) for r in ablation["rows"] for k in r["selection_returns"]})
    several = any(len(cells) > 1 for cells in groups.values())
    header = ["dataset", "row", "what it changes", "steps", *[f"eta_inv={e:g}" for e in etas]]
    header += [f"best (± SE over {'seeds' if several else 'episodes'})"]
    header += ["seeds' returns at the best"] if several else []
    header += ["InfoNCE / positive lowest (last 50 steps)"]
    table = []
    for (dataset, name), cells in groups.items():
        summary = row_summary(cells)
        metrics = [c["final_metrics"] for c in cells if "infonce" in c["final_metrics"]]
        values = [summary["selection_returns"].get(f"{e:g}") for e in etas]
        algo = cells[0].get("algo", "irvs")
        method = LABELS.get(algo, algo)
        label = (
            f"**{name}** (the protocol's {method} settings)" if all(c["is_protocol"] for c in cells) else name
        )
        table.append(
            [dataset, label, cells[0]["what"], f"{summary['steps']:.0f}"]
            + ["-" if v is None else f"{v:.1f}" for v in values]
            + [
                f"{summary['best_return']:.1f} ± {summary['best_se']:.1f} (eta_inv {summary['best_eta_inv']:g})"
            ]
            + ([" / ".join(f"{v:.0f}" for v in summary["per_seed"])] if several else [])
            + [
                f"{sum(m['infonce'] for m in metrics) / len(metrics):.3f} / "
                f"{sum(m['pos_is_lowest'] for m in metrics) / len(metrics):.2f}"
                if metrics
                else "-"
            ]
        )
    return markdown_table(header, table)


def budget_table(ablation: dict[str, Any]) -> list[str]:
    """The rows scored at earlier fractions of their budget (where the curve flattens): one line per point."""
    table = []
    for (dataset, name), cells in grouped(ablation).items():
        for cell in cells:
            if not cell.get("points"):  # an ablation JSON from before budget points has none
                continue
            end = {key: cell[key] for key in ("steps", "selection_returns", "selection_se")}
            for point in [*cell["points"], {**end, "cpu_seconds": cell["budget_cpu_seconds"]}]:
                got = ", ".join(
                    f"{point['selection_returns'][k]:.1f} ± {point['selection_se'][k]:.1f} (eta_inv {k})"
                    for k in point["selection_returns"]
                )
                table.append(
                    [dataset, name, cell["seed"], f"{point['cpu_seconds']:.0f}", point["steps"], got]
                )
    if not table:
        return []
    header = ["dataset", "row", "seed", "CPU s", "steps", "selection return (± SE over episodes)"]
    return [
        "Rows scored along their budget (the models saved on the way):",
        "",
        *markdown_table(header, table),
        "",
    ]


def outcomes_table(ablation: dict[str, Any]) -> list[str]:
    """What each cell's selection episodes did (a set that keeps paths): one line per (row, seed, eta_inv)."""
    table = []
    for (dataset, name), cells in grouped(ablation).items():
        for cell in cells:
            for eta, counts in cell.get("outcomes", {}).items():
                table.append([dataset, name, cell["seed"], eta, *counts.values()])
    if not table:
        return []
    names = list(next(c["outcomes"] for c in ablation["rows"] if c.get("outcomes")).values())[0]
    header = ["dataset", "row", "seed", "eta_inv", *names]
    return [
        "What the selection episodes did (`maze_paths.episode_outcomes`: pinned = the last "
        f"{PINNED_STEPS} steps within {PINNED_RADIUS:g} of one point, short of the goal):",
        "",
        *markdown_table(header, table),
        "",
    ]
