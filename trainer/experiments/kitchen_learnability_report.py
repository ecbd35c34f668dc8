"""The kitchen data's page, docs/results/kitchen-data.md: the controller check and BC's learnability check.

Every run of `python -m trainer.experiments.kitchen_learnability --docs DIR` saves its result as
DIR/kitchen-data/bc-<width>x<depth>-<episodes>ep-<steps>.json and rewrites the page from all of them, so runs at
several budgets stand side by side.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from trainer.experiments.core import markdown_table, render, save_results

PAGE = "kitchen-data.md"
FOLDER = "kitchen-data"


def result_name(result: dict[str, Any]) -> str:
    cfg = result["config"]
    return f"bc-{cfg['width']}x{cfg['depth']}-{cfg['data_episodes']}ep-{cfg['steps']}.json"


def load_all(docs: Path) -> list[dict[str, Any]]:
    """Every saved result, the smallest budget first."""
    paths = sorted((Path(docs) / FOLDER).glob("bc-*.json"))
    results = [json.loads(p.read_text()) for p in paths]
    return sorted(results, key=lambda r: (r["config"]["data_episodes"], r["config"]["steps"]))


def best(results: list[dict[str, Any]]) -> dict[str, Any]:
    """The run the page's verdict reads: the one with the highest ratio (ties: the smaller budget)."""
    return max(results, key=lambda r: (round(r["ratio"], 6), -r["config"]["steps"]))


def _rows(results: list[dict[str, Any]]) -> list[list[Any]]:
    c = results[0]["controller"]
    rows = [
        [
            f"scripted controller (noise {c['noise']:g})",
            "-",
            c["episodes"],
            f"{c['mean_tasks']:.2f}",
            "-",
            f"{c['all_four_rate']:.0%}",
            f"{c['mean_steps']:.0f}",
        ]
    ]
    for r in results:
        cfg, bc = r["config"], r["bc"]
        rows.append(
            [
                f"BC {cfg['width']}x{cfg['depth']} on {cfg['data_episodes']} `complete` episodes",
                f"{r['fit']['steps']:,} steps × {cfg['batch_size']} ({r['fit']['cpu_seconds']:.0f} CPU s)",
                bc["episodes"],
                f"{bc['mean_tasks']:.2f}",
                f"{r['ratio']:.0%}",
                f"{bc['all_four_rate']:.0%}",
                f"{bc['mean_steps']:.0f}",
            ]
        )
    return rows


def _phase_lines(results: list[dict[str, Any]]) -> list[str]:
    with_phases = [r for r in results if r.get("phases")]
    if not with_phases:
        return ["(no run measured the per-phase error: `--heldout-episodes 0` everywhere)"]
    r = max(with_phases, key=lambda r: r["config"]["steps"])
    cfg = r["config"]
    lines = [
        f"BC {cfg['width']}x{cfg['depth']} at {r['fit']['steps']:,} steps: its mean absolute action error against the "
        f"controller's noise-free action, by the controller's phase, on {cfg['heldout_episodes']} held-out noisy "
        f"controller episodes (env seeds from {cfg['heldout_seed']:,}; the noise itself is σ {cfg['noise']:g} per "
        "coordinate):",
        "",
    ]
    rows = [[name, row["steps"], f"{row['mean_abs_error']:.4f}"] for name, row in r["phases"].items()]
    return lines + markdown_table(["controller phase", "held-out steps", "mean abs action error"], rows)


def _failure_lines(results: list[dict[str, Any]]) -> list[str]:
    r = best(results)
    if "failures" not in r:
        return ["(not measured for the verdict's row: its run predates this diagnostic)"]
    fails = r["failures"]
    if not fails:
        return ["BC's best row completed all four tasks in every episode."]
    cfg = r["config"]
    lines = [
        f"BC {cfg['width']}x{cfg['depth']} at {r['fit']['steps']:,} steps on {cfg['data_episodes']} episodes (the "
        f"verdict's row): its {len(fails['episodes'])} episodes short of four tasks, each rolled out again alone "
        "with the controller reading every state BC reaches. The controller's phase over the last "
        f"{fails['tail_steps']} steps names what BC should be doing where it ends, and BC's action error there "
        "says whether it still follows the controller:",
        "",
    ]
    rows = [
        [row["seed"], f"{row['tasks']:.0f}", row["phase"], f"{row['tail_error']:.3f}"]
        for row in fails["episodes"]
    ]
    lines += markdown_table(
        ["env seed", "tasks (re-roll)", "controller's phase at the end", "BC's error there"], rows
    )
    return lines


def write_page(result: dict[str, Any], docs: Path) -> Path:
    """Save `result` beside the others and rewrite the page from all of them."""
    docs = Path(docs)
    save_results(docs / FOLDER / result_name(result), result)
    results = load_all(docs)
    top, cfg = best(results), results[0]["config"]
    c = top["controller"]
    verdict = (
        f"**Bar {'met' if top['passes'] else 'not met'}**: BC's best row (of {len(results)}, all on these same "
        f"starts) completes {top['bc']['mean_tasks']:.2f} "
        f"tasks per episode against the controller's {c['mean_tasks']:.2f} ({top['ratio']:.0%}; the bar is "
        f"{top['config']['bar']:.0%}), all four tasks in {top['bc']['all_four_rate']:.0%} of the episodes."
    )
    machine = top.get("machine") or {}
    present = [flag for flag, has in (machine.get("cpu_flags") or {}).items() if has]
    flags = ", ".join(present) or f"none of {'/'.join(machine.get('cpu_flags') or {}) or 'amx/avx512_bf16'}"
    page = render(
        PAGE,
        noise=f"{cfg['noise']:g}",
        eval_episodes=cfg["eval_episodes"],
        eval_seeds=f"{cfg['eval_seed']:,} .. {cfg['eval_seed'] + cfg['eval_episodes'] - 1:,}",
        bar=f"{cfg['bar']:.0%}",
        commands="\n".join(f"    {r['command']}" for r in results),
        table="\n".join(
            markdown_table(
                [
                    "policy",
                    "budget",
                    "episodes",
                    "tasks per episode",
                    "of the controller's",
                    "all four",
                    "mean steps",
                ],
                _rows(results),
            )
        ),
        verdict=verdict,
        phases="\n".join(_phase_lines(results)),
        failures="\n".join(_failure_lines(results)),
        machine=f"{machine.get('cpu_count', '?')} cores, CPU flags: {flags}; one torch thread per fit",
    )
    path = docs / PAGE
    path.write_text(page)
    return path


def learnability_line(docs: Path) -> str | None:
    """One sentence for the robotic page's controller section (None: no saved result)."""
    results = load_all(docs) if (Path(docs) / FOLDER).is_dir() else []
    if not results:
        return None
    top = best(results)
    cfg = top["config"]
    return (
        f"BC's learnability check on {cfg['data_episodes']} `complete` episodes ({cfg['width']}x{cfg['depth']}, "
        f"{top['fit']['steps']:,} steps): {top['bc']['mean_tasks']:.2f} tasks per episode on the same "
        f"{top['bc']['episodes']} starts, {top['ratio']:.0%} of the controller's (bar {cfg['bar']:.0%}: "
        f"{'met' if top['passes'] else 'not met'}; `docs/results/kitchen-data.md`)."
    )
