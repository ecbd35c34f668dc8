"""The navigation page, from the results files alone (`trainer reproduce navigation --doc-only`): the paper's
claims, one table per experiment, the models and budgets, the ablation, and `templates/navigation.md` filled in."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from trainer.experiments.core import load_results, markdown_table, render
from trainer.experiments.navigation.ablation import ABLATION_STEPS
from trainer.experiments.navigation.configuration import ABLATION, EXPERIMENTS, LABELS
from trainer.experiments.report import claims_table

VARIABLE = {"delta": "delta", "dim": "D", "radius": "epsilon"}
# At delta <= 1e-3 the first coordinates of the two goals differ by at most 0.001 (a tenth of the reach tolerance),
# which no feature the models learn resolves: every tilt lands on either goal about half the time (the paper's
# delta = 1e-4 claim), so a flat selection score there is the task's, not a flat landscape.
TILT_MIN_DELTA = 0.01
TITLES = {
    "delta": "Discontinuity (D = 2, test goals as in training)",
    "dim": "Dimension (independent goals, test goals as in training)",
    "radius": "Extrapolation (D = 2, trained on goal radius 0.1, tested on radius epsilon)",
}


def _cell(entry: dict[str, Any], seeds: int) -> str:
    return f"{entry['mean']:.3f} ± {entry['std']:.3f}" if seeds > 1 else f"{entry['mean']:.3f}"


def claims(results: dict[str, dict[str, Any]]) -> list[tuple[str, bool, str]]:
    """The paper's claims, each (statement, holds, measured). IRvS >= RvS allows one binomial standard error."""
    out: list[tuple[str, bool, str]] = []
    for exp, label in VARIABLE.items():
        res = results.get(exp)
        if res is None or not {"irvs", "rvs"} <= set(res["config"]["algos"]):
            continue
        n = res["config"]["test_episodes"] * len(res["config"]["seeds"])
        fails, all_rows = [], []
        for r in res["rows"]:
            i, e = r["algos"]["irvs"]["mean"], r["algos"]["rvs"]["mean"]
            se = np.sqrt(max(i * (1 - i) + e * (1 - e), 1e-12) / n)
            all_rows.append(f"{label}={r['value']:g}: {i:.3f} vs {e:.3f}")
            if i < e - se:
                fails.append(f"{label}={r['value']:g}: {i:.3f} < {e:.3f}")
        out.append((f"IRvS >= RvS at every {label}", not fails, "; ".join(fails or all_rows)))
    spreads, indistinct = [], []
    for exp, res in results.items():
        n_sel = res["config"]["selection_episodes"]
        for r in res["rows"]:
            sel = r.get("irvs_selection")
            if not sel or exp == "radius":  # the radius rows reuse the D=2 dataset's selection
                continue
            scores = list(sel["scores"].values())
            name = f"{VARIABLE[exp]}={r['value']:g}"
            if exp == "delta" and r["value"] < TILT_MIN_DELTA:
                indistinct.append(f"{name} (spread {max(scores) - min(scores):.2f})")
                continue
            spreads.append((name, max(scores) - min(scores), max(scores)))
    if spreads:
        # Two binomial standard errors of the best score on the selection episodes.
        flat = [
            f"{name} (spread {d:.2f})"
            for name, d, p in spreads
            if d < 2 * np.sqrt(max(p * (1 - p), 0.01) / n_sel)
        ]
        out.append(
            (
                "the selection scores differ across eta_inv (the tilt matters): best - worst > 2 standard errors "
                f"in every dataset whose goals the state tells apart (independent goals, delta >= {TILT_MIN_DELTA:g})",
                not flat,
                (
                    "flat: " + ", ".join(flat)
                    if flat
                    else ", ".join(f"{name}: {d:.2f}" for name, d, _ in spreads)
                )
                + (f"; not expected to differ: {', '.join(indistinct)}" if indistinct else ""),
            )
        )
    res = results.get("delta")
    if res is None:
        return out
    d4 = next((r for r in res["rows"] if abs(r["value"] - 1e-4) < 1e-12), None)
    traj = res.get("trajectories", {})
    if d4 is not None and "irvs" in d4["algos"] and "rvs" in d4["algos"]:
        i = d4["algos"]["irvs"]["mean"]
        hit = np.mean(np.array(traj["irvs"]["reached_goal"]) == traj["leftmost"]) if traj else float("nan")
        out.append(
            (
                "delta=1e-4: IRvS reaches the correct goal about half the time (0.35-0.65)",
                0.35 <= i <= 0.65,
                f"test success {i:.3f}; of the episodes that reached a goal, "
                f"{i / max(1e-9, 1 - d4['algos']['irvs']['no_goal_mean']):.0%} reached the left-most one; "
                f"{hit:.0%} of the trajectory figure's starts",
            )
        )
        e = d4["algos"]["rvs"]
        any_goal = np.mean(np.array(traj["rvs"]["reached_goal"]) >= 0) if traj else float("nan")
        out.append(
            (
                "delta=1e-4: RvS ends between the goals, rarely reaching either (no goal in >= 50% of episodes)",
                e["no_goal_mean"] >= 0.5,
                f"test success {e['mean']:.3f}, no goal reached in {e['no_goal_mean']:.1%} of test episodes; "
                f"{any_goal:.0%} of the trajectory figure's starts reach a goal",
            )
        )
    return out


def _protocol(res: dict[str, Any]) -> str:
    cfg = res["config"]
    selection = (
        f"separate training seed {cfg['selection_seed']}"
        if cfg["selection_seed"] is not None
        else "the seed-0 run itself"
    )
    head = (
        f"`{res['command']}`: training seed(s) {list(cfg['seeds'])}, {cfg['test_episodes']} test episodes per "
        f"(setting, algorithm, seed); IRvS eta_inv chosen on {selection} with {cfg['selection_episodes']} "
        f"selection episodes per candidate; "
    )
    timed = res.get("command_timings")
    if timed:
        wall, cpu = timed["wall"], timed["cpu"]
        cores = res.get("machine", {}).get("cpu_count")
        loads = res.get("machine", {}).get("load_average")
        load = f" (load average {loads[0]:.1f} at the end)" if loads else ""
        return head + (
            f"the whole command (every experiment it ran, from data to page) took {wall['total'] / 60:.1f} min "
            f"wall time here{f' on {cores} cores' if cores else ''}{load}: {wall['train'] / 60:.1f} min training "
            f"(data included), {wall['evaluate'] / 60:.1f} min evaluation, {cpu['total'] / 60:.1f} CPU-minutes over "
            "all its processes"
        )
    return (
        head
        + f"{res['timings']['total'] / 60:.1f} min wall time here"
        + (
            f" ({sum(res['cpu_timings'].values()) / 60:.1f} CPU-minutes in this process, training processes not "
            "counted)"
            if res.get("cpu_timings")
            else ""
        )
        + (
            f", {res['timings']['train'] / 60:.1f} of them training"
            if res["timings"]["train"]
            else " (evaluation only: every run is trained, or found in the cache, before the experiments; its "
            "CPU seconds are under Models and budgets)"
        )
    )


def _tables(results: dict[str, dict[str, Any]], rel: str, heading: str) -> list[str]:
    """One table per experiment (with its command), the no-goal line and the trajectory figure."""
    lines: list[str] = []
    for exp, title in TITLES.items():
        res = results.get(exp)
        lines += [f"{heading} {title}", ""]
        if res is None:
            lines += ["Not run yet.", ""]
            continue
        algos = res["config"]["algos"]
        seeds = len(res["config"]["seeds"])
        lines += [
            f"Produced by {_protocol(res)}.",
            "",
            "| " + " | ".join([VARIABLE[exp]] + [LABELS[a] for a in algos]) + " | IRvS eta_inv (selection "
            "success per candidate) | G corr. IRvS / RvS |",
            "| --- " * (len(algos) + 3) + "|",
        ]
        for r in res["rows"]:
            cells = [_cell(r["algos"][a], seeds) for a in algos]
            sel = r.get("irvs_selection")
            chosen = (
                f"{sel['eta_inv']:g} (" + ", ".join(f"{k}: {v:.2f}" for k, v in sel["scores"].items()) + ")"
                if sel
                else "-"
            )
            corr = " / ".join(
                f"{r['algos'][a]['return_agreement']['correlation']:.2f}"
                if r["algos"].get(a, {}).get("return_agreement")
                else "-"
                for a in ("irvs", "rvs")
            )
            lines.append(f"| {r['value']:g} | " + " | ".join(cells) + f" | {chosen} | {corr} |")
        no_goal = "; ".join(
            f"{VARIABLE[exp]}={r['value']:g}: "
            + ", ".join(f"{LABELS[a].split(' ')[0]} {r['algos'][a]['no_goal_mean']:.0%}" for a in algos)
            for r in res["rows"]
        )
        lines += [
            "",
            f"Episodes that reached neither goal within 5 steps: {no_goal}. G corr.: correlation of the model's G "
            "(eta_inv = 0) with the data's G at 1,000 dataset states (seed-0 run).",
            "",
        ]
        traj = res.get("trajectories")
        if traj:
            lines += [
                "#### Near a discontinuity (paper Figure 4b)",
                "",
                f"Goals {np.round(traj['goals'], 5).tolist()} (left-most: goal {traj['leftmost'] + 1}); "
                f"{res['config']['trajectory_starts']} starts uniform in [-1, 1]^2; the seed-"
                f"{res['config']['seeds'][0]} models of delta = {res['config']['trajectory_delta']:g}. Purple dots "
                "are where the episodes ended; circles are the reach tolerance.",
                "",
                f"![trajectories]({rel}/trajectories.png)",
                "",
            ]
    return lines


def _models(res: dict[str, Any]) -> str:
    cfg, tc = res["config"], res["train_configs"]
    lines = []
    if "irvs" in tc:
        c = tc["irvs"]
        lines.append(
            f"* **IRvS**: the `cpu` preset (`trainer/config.py` says why each value is what it is): energy net "
            f"{c['network']['width']}x{c['network']['depth']} (residual, "
            f"{'spectral norm' if c['network']['spectral_norm'] else 'plain dense layers'}), "
            f"{c['ebm']['num_counter_examples']} counter-examples from {c['ebm']['train_sampler']['steps']}-step "
            f"Langevin chains, gradient penalty weight {c['ebm']['grad_penalty_weight']:g}, G chains in the data's "
            f"[-1, 1]; inference {c['inference']['num_samples']} chains x {c['inference']['steps']} steps, argmin of "
            f"the tilted energy. eta_inv from {list(cfg['eta_grid'])}, chosen per dataset by success on selection "
            "episodes with training goals (episode seeds from 2,000,000; test episodes use seeds from 1,000,000), "
            "on a separate training seed in the full protocol; the extrapolation settings use the eta_inv chosen "
            "for their dataset."
        )
    if "rvs" in tc:
        c = tc["rvs"]
        lines.append(
            f"* **RvS** (explicit): categorical p(G|s) over {c['rvs']['num_atoms']} atoms and a return-conditioned "
            f"policy, both {c['rvs']['width']}x{c['rvs']['depth']} MLPs; G^ = argmax log p(G|s) + "
            f"{c['inference']['eta_inv']:g}·G (the paper's eta_inv, `trainer.config.default_eta_inv`)."
        )
    if "bc" in tc:
        c = tc["bc"]
        lines.append(f"* **BC**: {c['network']['width']}x{c['network']['depth']} MLP, MSE.")
    steps = {a: (c["optim"]["steps"], c["optim"]["batch_size"]) for a, c in tc.items()}
    fit = res.get("fit_seconds", {})
    spent = ", ".join(
        f"{LABELS[a].split(' ')[0]} {v['cpu_seconds']:.0f} CPU s ({v['wall_seconds']:.0f} s wall)"
        for a, v in fit.items()
        if isinstance(v, dict) and "cpu_seconds" in v
    )
    lines.append(
        "* **Budget**: the same number of training samples for every method ("
        + ", ".join(f"{LABELS[a].split(' ')[0]} {n} steps x batch {b}" for a, (n, b) in steps.items())
        + ")"
        + (f"; mean training time per run: {spent}" if spent else "")
        + ". The energy model spends several times the CPU seconds of the explicit models on the same samples "
        "(its counter-example chains); equal CPU seconds would give the explicit models more steps."
    )
    lines.append(
        "* The paper trains 10,000 steps with a 512x8 spectrally normalised energy net and 100-step chains, and "
        "2048x2 RvS networks with batch 16,384; here everything is sized for a shared 2-core CPU."
    )
    return "\n".join(lines)


def _ablation(res: dict[str, Any] | None, rel: str) -> str:
    if res is None:
        return "Not run yet (`trainer reproduce navigation --experiments ablation`)."
    grid = list(res["rows"][0]["mean_scores"])
    header = ["row", "what it changes", *[f"eta_inv={g}" for g in grid], "best", "G corr.", "grad-E norm +/-"]
    header += ["E range", "CPU s"]
    rows = []
    for r in res["rows"]:
        m = r["per_seed"][0]["metrics"]
        cpu = np.mean([s["fit_seconds"].get("cpu_seconds", np.nan) for s in r["per_seed"]])
        rows.append(
            [r["name"], r["what"], *(f"{r['mean_scores'][g]:.3f}" for g in grid)]
            + [f"{r['best']:.3f} (eta_inv {r['best_eta_inv']:g})", f"{r['correlation']:.2f}"]
            + [f"{m.get('grad_norm_pos', np.nan):.2f} / {m.get('grad_norm_neg', np.nan):.2f}"]
            + [f"{m.get('energy_range', np.nan):.2f}", f"{cpu:.0f}"]
        )
    seeds = ", ".join(str(x) for x in res["seeds"])
    lines = [
        f"Produced by `{res['command']}`. Dataset `{res['dataset']}` (D = 2, independent goals); every row is the "
        f"cpu preset with one change, trained on seed(s) {seeds} for {ABLATION_STEPS} steps (a quarter of the "
        'protocol\'s budget; rows named "full budget" train the protocol\'s steps, and "default, full budget" is '
        "the reported run) and scored by success on "
        f"{res['config']['selection_episodes']} selection episodes per eta_inv (episode seeds from 2,000,000: never "
        "the test episodes). \"G corr.\" is the correlation of the model's G (eta_inv = 0) with the data's G at "
        "1,000 dataset states; the gradient norms and the energy range are the training metrics of the last logged "
        "steps; CPU s is the training time of the row's run (rows without it share the default's runs).",
        "",
        *markdown_table(header, rows),
        "",
        "E over G at the data action (the default and each training change, 4 dataset states):",
        "",
        f"![E over G]({rel}/energy_over_G.png)",
    ]
    return "\n".join(lines)


def _status(results: dict[str, Any], quick: dict[str, Any]) -> str:
    missing = [e for e in EXPERIMENTS if e not in results]
    if not missing:
        return ""
    shown = [e for e in EXPERIMENTS if e in quick]
    if not results:
        where = (
            f"every table, plot and claim below is the --quick protocol's ({', '.join(shown)})"
            if shown
            else "there are no --quick results either"
        )
    else:
        where = 'its sections for them say "Not run yet"'
    return (
        f"**Status.** The full protocol has not been run for: {', '.join(missing)}; {where}. Run it with "
        "`trainer reproduce navigation` (finished runs in the work folder are reused)."
    )


def write_doc(docs_dir: Path, path: Path) -> Path:
    """Render the page from every results file in `docs_dir` (and `docs_dir/quick`); `docs_dir/notes.md`, when
    present (the written analysis), becomes its Notes section."""
    results = load_results(docs_dir, EXPERIMENTS)
    quick = load_results(Path(docs_dir) / "quick", EXPERIMENTS)
    ablation = load_results(docs_dir, [ABLATION]).get(ABLATION)
    if not results and not quick and ablation is None:
        raise ValueError(f"no navigation results in {docs_dir}; run `trainer reproduce navigation` first")
    rel = Path(docs_dir).name
    main = results or quick
    any_res = next(iter(main.values())) if main else None
    quick_lines: list[str] = []
    if quick and results:
        quick_lines = [
            "",
            "## The --quick variant",
            "",
            "The same models' seed-0 runs with the quick protocol (one seed, 300 test episodes, eta_inv chosen on "
            "300 separate selection episodes of the same run):",
            "",
            f"![quick: success against epsilon, D and delta]({rel}/quick/success.png)",
            "",
            *_tables(quick, f"{rel}/quick", "###"),
        ]
    notes = Path(docs_dir) / "notes.md"
    raw = [f"[`{rel}/{e}.json`]({rel}/{e}.json)" for e in results]
    raw += [f"[`{rel}/quick/{e}.json`]({rel}/quick/{e}.json)" for e in quick]
    if ablation is not None:
        raw.append(f"[`{rel}/{ABLATION}.json`]({rel}/{ABLATION}.json)")
    main_rel = rel if results else f"{rel}/quick"
    text = render(
        "navigation.md",
        status=_status(results, quick),
        size=f"{any_res['config']['size']:,}" if any_res else "100,000",
        noise=f"{any_res['config']['noise']:g}" if any_res else "0.1",
        models=_models(any_res) if any_res else "Not run yet.",
        claims="\n".join(claims_table(claims(main), ("paper claim", "holds here", "measured"))),
        rel=main_rel,
        tables="\n".join(_tables(main, main_rel, "###")),
        ablation=_ablation(ablation, rel),
        quick="\n".join(quick_lines),
        notes=notes.read_text().strip() if notes.is_file() else "None written.",
        raw=", ".join(raw) + ".",
    )
    Path(path).write_text(text)
    return Path(path)
