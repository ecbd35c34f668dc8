"""The robotic page, from the results JSON alone (`trainer reproduce robotic --doc-only`): the per-cell means and
standard errors, the claims, the learning-curve PNGs, the timings, and `templates/robotic.md` filled in."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from trainer.experiments.core import mean_and_se, render
from trainer.experiments.kitchen_learnability_report import learnability_line
from trainer.experiments.report import claims_table
from trainer.experiments.robotic.ablation import ablation_section
from trainer.experiments.robotic.configuration import (
    DATA_VERSION,
    LABELS,
    SELECTION_SEED_BASE,
    TEST_SEED_BASE,
)
from trainer.experiments.robotic.protocol import best_kitchen_irvs
from trainer.figures import pyplot

# How the page says each selection rule picks.
_RULE_TEXT = {
    "best": "the one with the highest mean return",
    "one_se": "the least tilt whose mean return is within one standard error (over the selection episodes) of "
    "the highest",
}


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
    plt = pyplot()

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
    """Render `templates/robotic.md` from `results` (and the ablation's, when run) into `path`, with the curve
    PNGs in `path`'s folder `robotic/`."""
    cfg = results["config"]
    train = cfg["train"]
    curves = plot_curves(results, path.parent / "robotic")
    text = render(
        "robotic.md",
        command=command,
        machine=results["machine"],
        cpu_seconds=f"{cfg['cpu_seconds']:.0f}",
        seeds=", ".join(map(str, cfg["seeds"])),
        selection_seed=cfg["selection_seed"],
        selection_episodes=cfg["selection_episodes"],
        selection_seed_base=SELECTION_SEED_BASE,
        irvs_grid=list(cfg["eta_grid"].get("irvs", [])),
        rvs_grid=list(cfg["eta_grid"].get("rvs", [])),
        selection_rule=_RULE_TEXT[cfg.get("selection_rule", "best")],
        test_episodes=cfg["test_episodes"],
        test_seed_base=TEST_SEED_BASE,
        curve_fractions=", ".join(f"{f:g}" for f in cfg["curve_fractions"]),
        curve_episodes=cfg["curve_episodes"],
        status=_block(_status(results)),
        claims=_block(
            claims_table(rows)
            if (rows := claims(results))
            else ["No dataset has every method at every seed yet."]
        ),
        results=_block(_result_rows(results)),
        curves=_block(line for file in curves for line in (f"![{file.stem}](robotic/{file.name})", "")),
        selection=_block(_selection_section(results)),
        kitchen_model=_block(_kitchen_model_section(results)),
        controller=_block(_controller_section(results, path.parent)),
        ablation=_block(ablation_section(ablation, cfg["cpu_seconds"])),
        timings=_block(timings_section(results.get("timings") or [])),
        datasets=_block(_dataset_rows(results)),
        width=train["network"]["width"],
        depth=train["network"]["depth"],
        batch_size=train["optim"]["batch_size"],
        lr=train["optim"]["lr"],
        lr_decay=train["optim"]["lr_decay"],
        lr_decay_steps=train["optim"]["lr_decay_steps"],
        return_definition=train["data"]["return_definition"],
        spectral_norm=train["network"]["spectral_norm"],
        grad_penalty_weight=train["ebm"]["grad_penalty_weight"],
        counter_examples=train["ebm"]["num_counter_examples"],
        train_sampler_steps=train["ebm"]["train_sampler"]["steps"],
        inference_samples=train["inference"]["num_samples"],
        inference_steps=train["inference"]["steps"],
        method_settings=_block(_method_settings(cfg)),
        rvs_atoms=train["rvs"]["num_atoms"],
        rvs_width=train["rvs"]["width"],
        rvs_depth=train["rvs"]["depth"],
        d3rlpy_batch_size=cfg["d3rlpy_batch_size"],
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def _block(lines: Any) -> str:
    """Markdown lines as one template value: each line ends with a newline (none: the empty string)."""
    return "".join(f"{line}\n" for line in lines)


def _status(results: dict[str, Any]) -> list[str]:
    """What the page says before its claims when the run is smaller than the protocol or not complete."""
    lines = []
    if results["config"].get("reduced"):
        lines += [f"**Reduced run.** {results['config']['reduced']}", ""]
    stale = [
        f"{name} (data version {d['data_version']})"
        for name, d in results.get("datasets", {}).items()
        if d.get("data_version", DATA_VERSION[d["kind"]]) != DATA_VERSION[d["kind"]]
    ]
    if stale:
        versions = ", ".join(f"{kind} {v}" for kind, v in DATA_VERSION.items())
        lines += [
            f"**Older data.** These numbers come from data the generators no longer make: {'; '.join(stale)}; "
            f"today's generators write {versions} (what changed: `DATA_VERSION` in "
            "`trainer/experiments/robotic/configuration.py`; the kitchen data's checks: "
            "`docs/results/kitchen-data.md`). The dataset notes below describe today's data; rerun the command "
            "above to measure on it.",
            "",
        ]
    if results.get("missing"):
        lines += [
            "**Not run yet** (the command above trains and scores them, reusing everything cached): "
            + "; ".join(results["missing"])
            + ".",
            "",
        ]
    return lines


def _result_rows(results: dict[str, Any]) -> list[str]:
    """One table row per (dataset, method): the normalised score over seeds and what its runs did."""
    lines = []
    for name, methods in cells(results).items():
        for algo in results["config"]["algos"]:
            if algo not in methods:
                continue
            cell = methods[algo]
            eta = cell["rows"][0]["eta_inv"]
            lines.append(
                f"| {name} | {LABELS[algo]} | {cell['score']:.1f} ± {cell['se']:.1f} (n={len(cell['rows'])}) | "
                f"{cell['return']:.2f} | {cell['success']:.0%} | {'-' if eta is None else f'{eta:g}'} | "
                f"{cell['steps']:.0f} | {cell['samples']:.0f} |"
            )
    return lines


def _selection_section(results: dict[str, Any]) -> list[str]:
    if not results.get("selection"):
        return []
    lines = [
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
    return [*lines, ""]


def _kitchen_model_section(results: dict[str, Any]) -> list[str]:
    best = best_kitchen_irvs(results)
    if best is None:
        return []
    return [
        "## The protocol's kitchen model",
        "",
        f"`--export-kitchen ONNX` writes the IRvS run with the best return on the selection episodes among the "
        f"kitchen IRvS runs: {best['dataset']}, training seed {best['seed']}, {best['budget_cpu_seconds']:.0f} "
        f"CPU s ({best['steps']} steps), eta_inv {best['eta_inv']:g}; selection return "
        f"{best['selection_return']:.2f} tasks, **test score {best['normalized_score']:.1f}** "
        f"({best['mean_return']:.2f} tasks over {len(best['returns'])} test episodes); its card says the same. "
        "The served `models/kitchen.onnx` is instead one long run at the budget it needs "
        "(`trainer reproduce kitchen-model`, `docs/results/kitchen-model.md`).",
        "",
    ]


def _controller_section(results: dict[str, Any], docs: Path) -> list[str]:
    c = results.get("controller")
    if not c:
        return []
    per_task = ", ".join(f"{k} {v:.0%}" for k, v in c["per_task_rate"].items())
    learnability = learnability_line(docs)
    return [
        "## Scripted kitchen controller",
        "",
        f"{c['episodes']} seeded episodes (reset noise as above, the data's action noise σ {c.get('noise', 0):g}, "
        "280-step limit; `python -m trainer.experiments.kitchen_learnability` for BC's learnability check): all four "
        f"tasks in **{c['all_four_rate']:.0%}**; per task: {per_task}; mean length {c['mean_steps']:.0f} steps "
        f"(longest {c['max_steps']}).",
        "",
        *([learnability, ""] if learnability else []),
    ]


def _dataset_rows(results: dict[str, Any]) -> list[str]:
    lines = []
    for name, d in results["datasets"].items():
        by_tasks = (
            "/".join(str(v) for v in d["episodes_by_tasks"].values()) if "episodes_by_tasks" in d else "-"
        )
        lines.append(
            f"| {name} | {d['episodes']} | {d['transitions']} | {d['mean_length']:.0f} | {d['terminated']} | "
            f"{d['return_mean']:.2f} [{d['return_min']:.0f}, {d['return_max']:.0f}] | {by_tasks} | "
            f"{d['ref_min_score']:.2f} / {d['ref_max_score']:.2f} | {d['cpu_seconds']:.0f} |"
        )
    return lines


def _method_settings(cfg: dict[str, Any]) -> list[str]:
    """The configuration's per-method and per-kind settings, and why G is scaled by percentiles when it is."""
    lines = [
        f"- {LABELS.get(algo, algo)}'s own settings (over the shared ones above): `{json.dumps(over, sort_keys=True)}`"
        for algo, over in cfg.get("method_train", {}).items()
        if over
    ]
    lines += [
        f"- {LABELS.get(algo, algo)}'s own settings on the {kind} datasets (over the above): "
        f"`{json.dumps(over, sort_keys=True)}`"
        for kind, methods in cfg.get("kind_train", {}).items()
        for algo, over in methods.items()
        if over
    ]
    lines += [
        f"- {LABELS.get(algo, algo)}'s own inference settings, at every evaluation and in kitchen.onnx's card: "
        f"`{json.dumps(over, sort_keys=True)}`"
        for algo, over in cfg.get("method_inference", {}).items()
        if over
    ]
    if any(
        over.get("data", {}).get("return_scaling") == "percentile"
        for over in cfg.get("method_train", {}).values()
    ):
        lines.append(
            "- Why the return-conditioned methods scale G by percentiles: on the kitchen data the average "
            "return-to-go peaks where a task completes near an episode's end (G up to 1.0, while most G lie "
            "near 0), so min-max scaling puts nearly every G next to -1 and a counter-example with another G "
            "is told apart by G alone. The 2nd and 98th percentiles map to -1 and 1 instead (beyond them G is "
            "clipped); on PointMaze they are the min and max, so its G is the same either way "
            "(`docs/results/return-scaling.md`; `python -m trainer.diagnostics DATASET` prints both "
            "scalings' spread for a dataset)."
        )
    return lines
