"""The kitchen data's page, docs/results/kitchen-data.md: the controller check and the learnability check.

Every run of `python -m trainer.experiments.kitchen_learnability --docs DIR` saves its result as
DIR/kitchen-data/<algo>-<data id>-<width>x<depth>-<episodes>ep-<steps>[-c<chain steps>][-n<counter-examples>]
[-floor<f>][-seed<s>].json and rewrites the page from all of them, so runs at several budgets, data versions,
policies and training seeds stand side by side. The bar is BC's: the verdict reads BC's rows only, and the energy
models' rows say how far their cloning is from it on the same data and starts.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from trainer.config import ACTIVATION_LABELS
from trainer.datagen.variants import KITCHEN_ID_VERSION
from trainer.experiments.core import markdown_table, mean_and_se, render, save_results
from trainer.experiments.robotic.configuration import LABELS

# The policies the check trains: explicit BC (the bar's) and the two energy models.
ALGOS = ("bc", "irvs", "ibc")
ENERGY_ALGOS = ("irvs", "ibc")

PAGE = "kitchen-data.md"
FOLDER = "kitchen-data"
# Training seeds a row needs before the page's verdict reads it: one run's rollout score moves far more than its
# standard error says (batch-of-50 and batch-of-1 rollouts of one model part ways), so the bar is on the mean of
# three fits.
MIN_SEEDS = 3


def result_name(result: dict[str, Any]) -> str:
    cfg = result["config"]
    algo = cfg["algo"]
    name = f"{algo}-{data_id(result)}-{cfg['width']}x{cfg['depth']}-{cfg['data_episodes']}ep-{cfg['steps']}"
    if algo in ENERGY_ALGOS:
        name += f"-c{cfg['chain_steps']}"
        if cfg["counter_examples"] != 8:
            name += f"-n{cfg['counter_examples']}"
        if cfg.get("proposal_scale"):
            name += f"-q{cfg['proposal_scale']:g}x{cfg['proposal_samples']}"
        if cfg.get("activation", "relu") != "relu":
            name += f"-{cfg['activation']}"
    if cfg.get("obs_std_floor"):
        name += f"-floor{cfg['obs_std_floor']:g}"
    if cfg.get("train_seed"):
        name += f"-seed{cfg['train_seed']}"
    return name + ".json"


def load_all(docs: Path) -> list[dict[str, Any]]:
    """Every saved result, BC's first, then the smallest budget first."""
    paths = sorted((Path(docs) / FOLDER).glob("*.json"))
    results = [json.loads(p.read_text()) for p in paths]
    return sorted(
        results,
        key=lambda r: (
            ALGOS.index(r["config"]["algo"]),
            r["config"]["data_episodes"],
            r["config"]["steps"],
            r["config"].get("chain_steps", 0),
            r["config"].get("obs_std_floor", 0.0),
            r["config"].get("train_seed", 0),
        ),
    )


def data_id(result: dict[str, Any]) -> str:
    """The dataset's id without its namespace, e.g. "complete-v2" (its data version: each version has its own
    controller)."""
    return Path(result["data"]["path"]).name


def recipe(result: dict[str, Any]) -> tuple:
    """What a row of the page is: the data version and the config but the training seed (runs differing only in
    it are one row)."""
    cfg = {"obs_std_floor": 0.0, "activation": "relu", **result["config"]}
    kept = sorted((k, v) for k, v in cfg.items() if k not in ("train_seed", "heldout_episodes"))
    return (data_id(result), *kept)


def rows_of(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The results grouped into rows (one per recipe, in load order): each row's runs, its mean tasks per episode
    over the training seeds, the standard error of that mean across seeds (0 with one seed) and its ratio to
    the controller's."""
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault(recipe(r), []).append(r)
    rows = []
    for runs in groups.values():
        mean, se = mean_and_se([r["policy"]["mean_tasks"] for r in runs])
        controller = runs[0]["controller"]["mean_tasks"]
        rows.append(
            {
                "runs": runs,
                "seeds": [r["config"].get("train_seed", 0) for r in runs],
                "mean_tasks": mean,
                "se": se,
                "ratio": mean / max(controller, 1e-9),
                "all_four_rate": float(np.mean([r["policy"]["all_four_rate"] for r in runs])),
                "mean_steps": float(np.mean([r["policy"]["mean_steps"] for r in runs])),
            }
        )
    return rows


def best(results: list[dict[str, Any]], algo: str = "bc") -> dict[str, Any]:
    """The row the page's verdict reads (for `algo`; BC's for the bar): of its rows with at least MIN_SEEDS
    training seeds (all its rows when none has), the one with the highest mean ratio (ties: the smaller
    budget)."""
    rows = rows_of([r for r in results if r["config"]["algo"] == algo])
    seeded = [row for row in rows if len(row["runs"]) >= MIN_SEEDS] or rows
    return max(seeded, key=lambda row: (round(row["ratio"], 6), -row["runs"][0]["config"]["steps"]))


def passes(row: dict[str, Any]) -> bool:
    return len(row["runs"]) >= MIN_SEEDS and row["ratio"] >= row["runs"][0]["config"]["bar"]


def policy_name(cfg: dict[str, Any]) -> str:
    """E.g. "BC 256x4" or "IRvS 128x2, 10-step chains x 8"."""
    algo = cfg["algo"]
    name = f"{LABELS[algo]} {cfg['width']}x{cfg['depth']}"
    if algo in ENERGY_ALGOS:
        name += f", {cfg['chain_steps']}-step chains x {cfg['counter_examples']}"
        if cfg.get("proposal_scale"):
            name += f", ranking NCE over {cfg['proposal_samples']} draws at std {cfg['proposal_scale']:g}"
        if cfg.get("activation", "relu") != "relu":
            name += f", {ACTIVATION_LABELS[cfg['activation']]} energy net"
    return name


def _recipe_name(cfg: dict[str, Any]) -> str:
    floor = cfg.get("obs_std_floor", 0.0)
    return f"{policy_name(cfg)} on {cfg['data_episodes']} `complete` episodes" + (
        f", obs std floor {floor:g}" if floor else ""
    )


def _controller_row(result: dict[str, Any]) -> list[Any]:
    c = result["controller"]
    return [
        f"scripted controller (noise {c['noise']:g})",
        data_id(result),
        "-",
        "-",
        c["episodes"],
        f"{c['mean_tasks']:.2f}",
        "-",
        f"{c['all_four_rate']:.0%}",
        f"{c['mean_steps']:.0f}",
    ]


def _rows(results: list[dict[str, Any]]) -> list[list[Any]]:
    """Per data version (oldest first): its controller's row, then the policies' rows on it (BC's first)."""
    rows: list[list[Any]] = []
    versions = sorted({data_id(r) for r in results})
    for version in versions:
        mine = [r for r in results if data_id(r) == version]
        rows.append(_controller_row(mine[0]))
        for row in rows_of(mine):
            cfg, first = row["runs"][0]["config"], row["runs"][0]
            each = ", ".join(f"{r['policy']['mean_tasks']:.2f}" for r in row["runs"])
            tasks = f"{row['mean_tasks']:.2f}" + (
                f" ± {row['se']:.2f} ({each})" if len(row["runs"]) > 1 else ""
            )
            timed = [r["fit"]["cpu_seconds"] for r in row["runs"] if r["fit"]["cpu_seconds"] is not None]
            cpu = f"{np.mean(timed):.0f}" if timed else "?"
            rows.append(
                [
                    _recipe_name(cfg),
                    version,
                    f"{first['fit']['steps']:,} steps × {cfg['batch_size']} ({cpu} CPU s each)",
                    ", ".join(str(s) for s in row["seeds"]),
                    first["policy"]["episodes"],
                    tasks,
                    f"{row['ratio']:.0%}",
                    f"{row['all_four_rate']:.0%}",
                    f"{row['mean_steps']:.0f}",
                ]
            )
    return rows


def _phase_lines(results: list[dict[str, Any]]) -> list[str]:
    with_phases = [r for r in results if r.get("phases")]
    if not with_phases:
        return ["(no run measured the per-phase error: `--heldout-episodes 0` everywhere)"]
    # The verdict's row where one of its runs measured it, else the longest fit that did.
    verdict = [r for r in best(results)["runs"] if r.get("phases")]
    r = verdict[0] if verdict else max(with_phases, key=lambda r: r["config"]["steps"])
    cfg = r["config"]
    lines = [
        f"{_recipe_name(cfg)} ({data_id(r)}) at {r['fit']['steps']:,} steps: its mean absolute action error against the "
        f"controller's noise-free action, by the controller's phase, on {cfg['heldout_episodes']} held-out noisy "
        f"controller episodes (env seeds from {cfg['heldout_seed']:,}; the noise itself is σ {cfg['noise']:g} per "
        "coordinate):",
        "",
    ]
    rows = [[name, row["steps"], f"{row['mean_abs_error']:.4f}"] for name, row in r["phases"].items()]
    return lines + markdown_table(["controller phase", "held-out steps", "mean abs action error"], rows)


def _failure_lines(results: list[dict[str, Any]]) -> list[str]:
    # The verdict row's first seed (the one every row has).
    r = best(results)["runs"][0]
    if "failures" not in r:
        return ["(not measured for the verdict's row: its run predates this diagnostic)"]
    fails = r["failures"]
    if not fails:
        return ["BC's best row completed all four tasks in every episode."]
    cfg = r["config"]
    lines = [
        f"{_recipe_name(cfg)} at {r['fit']['steps']:,} steps, training seed {cfg.get('train_seed', 0)} (the "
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


def _clone_lines(results: list[dict[str, Any]]) -> list[str]:
    measured = [r for r in results if r.get("clone")]
    if not measured:
        return ["(no saved run has the clone check yet: it came after them; rerun a row's command)"]
    lines = [
        "Each run at up to 500 of its training data's states (seeded): the action's squared error against the data's "
        "(normalised units, eta_inv 0), and for the energy models the share of states where the sampler's pick is "
        "lower in energy than the data's action (at its best G) and the mean gap E(pick) - E(data). E is "
        "-log p up to a constant per state, so the gap is in nats: the data's noise in the D sampled coordinates "
        "(IRvS: 9 actions and G; IBC: the 9 actions) puts a noisy action about D/2 nats above the mode of a model "
        "that has that noise right; a gap near 0 is a landscape flatter than the data, whose argmin wanders.",
        "",
    ]
    rows = []
    for r in measured:
        clone, cfg = r["clone"], r["config"]
        below = clone.get("pick_below_data")
        rows.append(
            [
                _recipe_name(cfg) + f", seed {cfg.get('train_seed', 0)}",
                f"{r['fit']['steps']:,}",
                f"{clone['action_mse']:.4f}",
                "-" if below is None else f"{below:.0%} (mean gap {clone['mean_gap']:+.2f})",
                f"{r['policy']['mean_tasks']:.2f}",
            ]
        )
    return lines + markdown_table(
        ["policy", "steps", "action MSE", "pick below the data's action", "tasks per episode"], rows
    )


def _commands(results: list[dict[str, Any]]) -> str:
    """Each data version's commands (once each), today's first: an older version's rows were made by the
    generator of their day (the controller's git history), with the same command."""
    today = f"complete-v{KITCHEN_ID_VERSION}"
    versions = sorted({data_id(r) for r in results}, key=lambda v: (v != today, v))
    lines = []
    for version in versions:
        note = "today's generator" if version == today else "an earlier generator, same commands"
        lines.append(f"    # {version} ({note})")
        seen = dict.fromkeys(r["command"] for r in results if data_id(r) == version)
        lines += [f"    {command}" for command in seen]
    return "\n".join(lines)


def write_page(result: dict[str, Any], docs: Path) -> Path:
    """Save `result` beside the others and rewrite the page from all of them."""
    docs = Path(docs)
    save_results(docs / FOLDER / result_name(result), result)
    results = load_all(docs)
    bc_results = [r for r in results if r["config"]["algo"] == "bc"]
    cfg = results[0]["config"]
    first = results[0]
    if bc_results:
        top = best(results)
        first = top["runs"][0]
        c = first["controller"]
        seeds = len(top["runs"])
        verdict = (
            f"**Bar {'met' if passes(top) else 'not met'}**: BC's best row (of {len(rows_of(bc_results))}, all on "
            f"these same starts; the verdict reads rows fitted with at least {MIN_SEEDS} training seeds) completes "
            f"{top['mean_tasks']:.2f} tasks per episode"
            + (f" (± {top['se']:.2f} over {seeds} training seeds)" if seeds > 1 else " (one training seed)")
            + f" against the controller's {c['mean_tasks']:.2f} ({top['ratio']:.0%}; the bar is "
            f"{first['config']['bar']:.0%}), all four tasks in {top['all_four_rate']:.0%} of the episodes."
        )
        phases, fails = _phase_lines(bc_results), _failure_lines(bc_results)
    else:
        verdict = "**Bar not measured**: no BC row yet (`--algo bc`, three training seeds)."
        phases = fails = ["(no BC row yet)"]
    machine = first.get("machine") or {}
    present = [flag for flag, has in (machine.get("cpu_flags") or {}).items() if has]
    flags = ", ".join(present) or f"none of {'/'.join(machine.get('cpu_flags') or {}) or 'amx/avx512_bf16'}"
    page = render(
        PAGE,
        noise=f"{cfg['noise']:g}",
        eval_episodes=cfg["eval_episodes"],
        eval_seeds=f"{cfg['eval_seed']:,} .. {cfg['eval_seed'] + cfg['eval_episodes'] - 1:,}",
        bar=f"{cfg['bar']:.0%}",
        commands=_commands(results),
        table="\n".join(
            markdown_table(
                [
                    "policy",
                    "data",
                    "budget",
                    "training seeds",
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
        phases="\n".join(phases),
        failures="\n".join(fails),
        clone="\n".join(_clone_lines(results)),
        machine=f"{machine.get('cpu_count', '?')} cores, CPU flags: {flags}; one torch thread per fit",
    )
    path = docs / PAGE
    path.write_text(page)
    return path


def learnability_line(docs: Path) -> str | None:
    """One sentence for the robotic page's controller section (None: no saved result)."""
    results = load_all(docs) if (Path(docs) / FOLDER).is_dir() else []
    if not any(r["config"]["algo"] == "bc" for r in results):
        return None
    top = best(results)
    cfg = top["runs"][0]["config"]
    seeds = len(top["runs"])
    return (
        f"BC's learnability check on {cfg['data_episodes']} `{data_id(top['runs'][0])}` episodes "
        f"({cfg['width']}x{cfg['depth']}, "
        f"{top['runs'][0]['fit']['steps']:,} steps, {seeds} training seed{'s' if seeds > 1 else ''}): "
        f"{top['mean_tasks']:.2f} tasks per episode on the same {top['runs'][0]['policy']['episodes']} starts, "
        f"{top['ratio']:.0%} of the controller's (bar {cfg['bar']:.0%}: {'met' if passes(top) else 'not met'}; "
        "`docs/results/kitchen-data.md`)."
    )
