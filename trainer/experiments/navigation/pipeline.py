"""`run_navigation`: the delta, D and epsilon experiments end to end (every run trained first, then every roll-out,
then one results file per experiment), the ablation when asked, and the success plot from every results file."""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from trainer.datagen.leftmost import LeftmostSpec
from trainer.experiments.core import cpu_with_children, fit_seconds, load_results, machine, save_results
from trainer.experiments.navigation.ablation import run_ablation
from trainer.experiments.navigation.configuration import ABLATION, EXPERIMENTS, NavigationConfig, train_config
from trainer.experiments.navigation.plots import plot_success, plot_trajectories
from trainer.experiments.navigation.protocol import Navigation


def run_navigation(
    work: Path, docs_dir: Path, config: NavigationConfig, *, command: str = "", progress: bool = False
) -> dict[str, Any]:
    """Run `config.experiments`; each writes `docs_dir/<experiment>.json` (the delta experiment also draws the
    trajectory figure), then the success plot is redrawn from every results file present."""
    docs_dir.mkdir(parents=True, exist_ok=True)
    nav = Navigation(work, config, progress=progress)
    settings = {
        "delta": [(d, LeftmostSpec(dim=2, delta=d), 0.1) for d in config.deltas],
        "dim": [(d, LeftmostSpec(dim=d), 0.1) for d in config.dims],
        "radius": [(r, LeftmostSpec(dim=2), r) for r in config.radii],
    }
    # Every run the experiments need, trained first, `config.jobs` at a time (the quick protocol's seed first).
    needed = []
    seeds = list(config.seeds)
    if config.selection_seed is not None and config.selection_seed not in seeds:
        seeds.append(config.selection_seed)
    for seed in seeds:
        for exp in [e for e in config.experiments if e in EXPERIMENTS]:
            for _, spec, _ in settings[exp]:
                for algo in config.algos:
                    if algo == "irvs" or seed in config.seeds:
                        needed.append((spec, algo, seed))
    marks = [("start", *_usage())]
    nav.train(list(dict.fromkeys(needed)))
    marks.append(("train", *_usage()))
    nav.evaluate_all(
        [
            (spec, radius)
            for exp in config.experiments
            if exp in EXPERIMENTS
            for _, spec, radius in settings[exp]
        ]
    )
    marks.append(("evaluate", *_usage()))
    results: dict[str, Any] = {}
    for exp in [e for e in config.experiments if e in EXPERIMENTS]:
        started = time.perf_counter()
        before = nav.clock.snapshot()
        rows = [{"value": value, **nav.setting(spec, radius)} for value, spec, radius in settings[exp]]
        out: dict[str, Any] = {
            "experiment": exp,
            "command": command,
            "config": asdict(config),
            "train_configs": {a: train_config(a, "<dataset>", 0, config).to_dict() for a in config.algos},
            "rows": rows,
        }
        if exp == "delta" and {"irvs", "rvs"} <= set(config.algos):
            out["trajectories"] = plot_trajectories(nav, docs_dir / "trajectories.png")
        now = nav.clock.snapshot()
        out["timings"] = {k: v - before["wall"].get(k, 0.0) for k, v in now["wall"].items()}
        out["timings"]["total"] = time.perf_counter() - started
        out["cpu_timings"] = {k: v - before["cpu"].get(k, 0.0) for k, v in now["cpu"].items()}
        out["fit_seconds"] = _fit_seconds(
            nav, [(spec, a) for _, spec, _ in settings[exp] for a in config.algos]
        )
        out["machine"] = machine()
        save_results(docs_dir / f"{exp}.json", out)
        results[exp] = out
    marks.append(("experiments", *_usage()))
    # The whole command's wall time and CPU seconds of every process (training and evaluation workers included),
    # phase by phase, in every results file it wrote.
    command_timings = {
        kind: {
            name: after[k] - before[k] for (_, *before), (name, *after) in zip(marks, marks[1:], strict=False)
        }
        for k, kind in ((0, "wall"), (1, "cpu"))
    }
    for part in command_timings.values():
        part["total"] = sum(part.values())
    for exp, out in results.items():
        out["command_timings"] = command_timings
        save_results(docs_dir / f"{exp}.json", out)
    if ABLATION in config.experiments:
        results[ABLATION] = run_ablation(work, docs_dir, config, command=command, progress=progress)
    if any(e in EXPERIMENTS for e in config.experiments):
        plot_success(load_results(docs_dir, EXPERIMENTS), docs_dir / "success.png")
    return results


def _usage() -> tuple[float, float]:
    """Wall seconds and the CPU seconds of this process and its finished children (the sweep's workers)."""
    return time.perf_counter(), cpu_with_children()


def _fit_seconds(nav: Navigation, runs: list[tuple[LeftmostSpec, str]]) -> dict[str, dict[str, float]]:
    """Mean training wall and CPU seconds per algorithm over the experiment's runs (every seed)."""
    times: dict[str, list[dict[str, float]]] = {}
    seeds = set(nav.config.seeds) | ({nav.config.selection_seed} - {None})
    for spec, algo in dict.fromkeys(runs):
        for seed in sorted(seeds):  # type: ignore[type-var]
            config, label = nav.run_config(spec, algo, seed)
            recorded = fit_seconds(nav.sweep.run_dir(config, label))
            if recorded:
                times.setdefault(algo, []).append(recorded)
    return {
        algo: {k: float(np.mean([v[k] for v in vs])) for k in ("wall_seconds", "cpu_seconds")}
        for algo, vs in sorted(times.items())
    }
