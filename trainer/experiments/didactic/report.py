"""The didactic page, from `didactic.json` alone (`trainer reproduce didactic --doc-only`): the claims, the notes,
the rollout table and `templates/didactic.md` filled in."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from clients.envs.four_goal_room import GOAL_REWARDS
from trainer.experiments.core import load_results, markdown_table, render
from trainer.experiments.didactic.configuration import GOAL_NAMES, QUICK_ROLLOUTS
from trainer.experiments.report import claims_table


def _setting(results: dict[str, Any], eta_inv: float, select: str) -> dict[str, Any] | None:
    return next((s for s in results["settings"] if s["eta_inv"] == eta_inv and s["select"] == select), None)


def _shares(setting: dict[str, Any]) -> str:
    fr = setting["goal_fractions"]
    return ", ".join(f"{name}: {fr[name]:.1%}" for name in GOAL_NAMES)


def claims(results: dict[str, Any]) -> list[tuple[str, bool, str]]:
    """The issue's acceptance claims, each (statement, holds, measured)."""
    out: list[tuple[str, bool, str]] = []
    sample = _setting(results, 0.0, "sample")
    if sample is not None:
        fr = sample["goal_fractions"]
        out.append(
            (
                "eta_inv = 0 (`sample`, a draw from p(a, G | s)): each goal reached 25% +- 8% of the time",
                all(abs(fr[name] - 0.25) <= 0.08 for name in GOAL_NAMES),
                _shares(sample),
            )
        )
        mass = sample["p_return_at_s0"]["mass_near"]
        total = sum(mass.values())
        out.append(
            (
                "eta_inv = 0: the sampled p(G | s0) has its mass on the four returns (>= 80% within 0.125 "
                "of them, each >= 5%)",
                total >= 0.8 and min(mass.values()) >= 0.05,
                ", ".join(f"G={k}: {v:.1%}" for k, v in mass.items()) + f" (total {total:.1%})",
            )
        )
    tilted = _setting(results, 5.0, "argmin")
    if tilted is not None:
        fr = tilted["goal_fractions"]
        out.append(
            (
                "eta_inv = 5: the +1 goal in at least 95%",
                fr[GOAL_NAMES[0]] >= 0.95,
                f"{fr[GOAL_NAMES[0]]:.1%}",
            )
        )
    worst = max(s["goal_fractions"]["none"] for s in results["settings"])
    out.append(
        ("at most 10% of rollouts end without a goal (every setting)", worst <= 0.10, f"worst {worst:.1%}")
    )
    return out


def _notes(results: dict[str, Any]) -> str:
    """Reading of the claims, from this run's numbers."""
    notes = ["**Reading.**"]
    sample = _setting(results, 0.0, "sample")
    if sample is not None:
        mass = sum(sample["p_return_at_s0"]["mass_near"].values())
        grid = sample["p_return_at_s0"]["grid_mass_near"]
        notes.append(
            f"The sampled p(G | s0) at eta_inv = 0 puts {mass:.0%} of its mass within 0.125 of the four returns, "
            f"against {_uniform_share():.0%} for a uniform law over [-1, 1] and {sum(grid.values()):.0%} for the "
            "model's own density exp(-E) on the grid."
        )
        fr = sample["goal_fractions"]
        outside = [f"{name} at {fr[name]:.1%}" for name in GOAL_NAMES if abs(fr[name] - 0.25) > 0.08]
        se = float(np.sqrt(0.25 * 0.75 / results["config"]["rollouts"]))
        if outside:
            notes.append(
                f"At eta_inv = 0 {', '.join(outside)} fall outside 25% +- 8% (one binomial standard error is "
                f"{se:.1%} with {results['config']['rollouts']} rollouts). The policy re-draws a chain at every "
                "step, so a goal's share is set by the first few draws near the start region."
            )
        else:
            notes.append(
                f"Every goal's share at eta_inv = 0 is within 25% +- 8% (one binomial standard error: {se:.1%})."
            )
    softmax = _setting(results, 0.0, "softmax")
    if softmax is not None:
        notes.append(
            "Weighting the chains' final energies instead (`softmax`) gives "
            f"{_shares(softmax)}: the chains settle in the modes of E (their step noise is far below the "
            "temperature of exp(-E)), and the deepest mode's end energy outweighs the mass of the others; the "
            "start weights of `sample` give each basin the mass the density puts in it."
        )
    tilted = _setting(results, 5.0, "argmin")
    if tilted is not None:
        fr = tilted["goal_fractions"]
        notes.append(f"At eta_inv = 5 the tilt sends {fr[GOAL_NAMES[0]]:.1%} of the rollouts to the +1 goal.")
    return " ".join(notes)


def _uniform_share(window: float = 0.125) -> float:
    """Share of a uniform law over the return box [-1, 1] within `window` of the four returns."""
    grid = np.linspace(-1.0, 1.0, 20_001)
    return float(np.mean(np.min(np.abs(grid[:, None] - GOAL_REWARDS[None, :]), axis=1) <= window))


def _rollout_table(results: dict[str, Any]) -> str:
    rows = []
    for s in results["settings"]:
        fr = s["goal_fractions"]
        rows.append(
            [
                f"{s['eta_inv']:g}",
                s["select"],
                *(f"{fr[name]:.1%}" for name in GOAL_NAMES),
                f"{fr['none']:.1%}",
            ]
            + [f"{s['mean_return']:+.3f}", f"{s['mean_steps']:.1f}"]
        )
    header = ["eta_inv", "select", *GOAL_NAMES, "no goal", "mean return", "mean steps"]
    return "\n".join(markdown_table(header, rows))


def _diagnostics(results: dict[str, Any], rel: str) -> str:
    diag = results.get("diagnostics")
    if not diag:
        return "Not recorded in this results file."
    agree = diag["return_agreement"]
    curves = diag["energy_over_return"]
    ranges = ", ".join(f"{r:.2f}" for r in curves.get("range", []))
    return (
        f"At {agree['states']} dataset states, the G the model picks at eta_inv = 0 (argmin chain) correlates "
        f"{agree['correlation']:.2f} with the G recorded in the data (normalised: model mean "
        f"{agree['model_mean']:+.2f}, data mean {agree['data_mean']:+.2f}). E over the whole G range at the data "
        f"action moves by {ranges} at four dataset states (a flat curve would give the tilt nothing to act on):"
        f"\n\n![E over G]({rel}/didactic_energy_over_G.png)"
    )


def _figures(results: dict[str, Any], rel: str) -> str:
    lines = []
    for s in results["settings"]:
        lines += [
            f"eta_inv = {s['eta_inv']:g} ({s['select']}): (i) the chosen action at a grid of states, coloured by "
            "the predicted G; (ii) p(G | s0) tilted by exp(eta_inv G); (iii) the joint over (action angle, G).",
            "",
            f"![eta_inv = {s['eta_inv']:g}]({rel}/{s['figure']})",
            "",
        ]
    return "\n".join(lines).rstrip()


def write_doc(docs_dir: Path, path: Path) -> Path:
    """Render the page from `docs_dir/didactic.json` (and `docs_dir/quick/didactic.json` when present)."""
    results = load_results(docs_dir, ["didactic"]).get("didactic")
    quick = load_results(Path(docs_dir) / "quick", ["didactic"]).get("didactic")
    if results is None and quick is not None:
        results, quick = (
            quick,
            None,
        )  # only the quick protocol has run: the page is its (and says so by command)
    if results is None:
        raise ValueError(f"no didactic results in {docs_dir}; run `trainer reproduce didactic` first")
    rel = Path(docs_dir).name
    train = results["config"]["train"]
    net, ebm, opt, inf = train["network"], train["ebm"], train["optim"], train["inference"]
    fit = results.get("fit_seconds") or {}
    load = results.get("machine", {}).get("load_average")
    timing = (
        f"Training took {fit.get('wall_seconds', 0):.0f} s of wall time and {fit.get('cpu_seconds', 0):.0f} CPU "
        f"seconds (one torch thread), the whole command {results['total_seconds']:.0f} s"
        + (
            f" (load average {load[0]:.1f} on {results['machine']['cpu_count']} cores at the end)"
            if load
            else ""
        )
        + f"; CPU flags {results.get('machine', {}).get('cpu_flags', {})}."
    )
    quick_section = ""
    if quick:
        quick_section = "\n".join(
            [
                "",
                f"## The --quick variant (`{quick['command']}`)",
                "",
                f"The same training run, {quick['config']['rollouts']} rollouts per setting "
                f"(results in [`{rel}/quick/didactic.json`]({rel}/quick/didactic.json)):",
                "",
                *claims_table(claims(quick)),
                "",
                _rollout_table(quick),
                "",
            ]
        )
    notes_file = Path(docs_dir) / "notes.md"
    text = render(
        "didactic.md",
        written_notes=notes_file.read_text().strip() if notes_file.is_file() else "None written.",
        command=results["command"] or "trainer reproduce didactic",
        quick_rollouts=QUICK_ROLLOUTS,
        episodes=results["config"]["episodes"],
        net=f"{net['width']}x{net['depth']} (residual, {'spectral norm' if net['spectral_norm'] else 'plain dense layers'})",
        batch=opt["batch_size"],
        steps=opt["steps"],
        lr=f"{opt['lr']:g}",
        counter=ebm["num_counter_examples"],
        chain_steps=ebm["train_sampler"]["steps"],
        penalty=f"{ebm['grad_penalty_weight']:g}",
        inf_chains=inf["num_samples"],
        inf_steps=inf["steps"],
        timing=timing,
        claims="\n".join(claims_table(claims(results))),
        notes=_notes(results),
        rollouts=results["config"]["rollouts"],
        rollout_table=_rollout_table(results),
        figures=_figures(results, rel),
        diagnostics=_diagnostics(results, rel),
        quick_section=quick_section,
    )
    Path(path).write_text(text)
    return Path(path)
