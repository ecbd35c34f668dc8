"""The paper's didactic example (section 3.2, Figure 2): IRvS on the four-goal room, for eta_inv = 0 and 5.

`trainer reproduce didactic` generates the dataset, trains IRvS, rolls out 200 episodes from the start region
for each setting, draws the Figure 2 panels (policy over the room, p(G | s0), joint over (action angle, G)) and
rewrites docs/results/didactic.md with the measured numbers.

p(G | s0) and the joint are computed exactly from the model on a grid: p(a, G | s0) is proportional to
exp(-E(s0, a, G)) over the normalised box, tilted by exp(eta_inv * G); marginals are sums over the grid.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from clients.envs.four_goal_room import GOAL_REWARDS, GOALS
from trainer.config import TrainConfig, merge, preset
from trainer.datagen.didactic import generate_didactic
from trainer.diagnostics import diagnose, plot_energy_over_return
from trainer.evaluate import evaluate
from trainer.experiments.core import (
    Clock,
    cached_fit,
    load_results,
    machine,
    markdown_table,
    render,
    run_dir_for,
    save_results,
)
from trainer.experiments.report import claims_table
from trainer.figures import pyplot
from trainer.run import TrainedPolicy, load_policy

log = logging.getLogger(__name__)

GOAL_NAMES = [f"{r:+g} ({int(x):+d},{int(y):+d})" for r, (x, y) in zip(GOAL_REWARDS, GOALS, strict=True)]


@dataclass(frozen=True)
class DidacticSetting:
    """One evaluated setting of Figure 2."""

    # Exponential tilt.
    eta_inv: float
    # Chain selection rule (service.protocol.sampler): `sample` draws from p(a, G | s) itself (the eta_inv = 0
    # claim is about that distribution); `softmax` weighs the chains' final energies instead, shown beside it.
    select: str


@dataclass(frozen=True)
class DidacticConfig:
    # Episodes in the generated dataset.
    episodes: int = 2000
    # Seed of data, training and evaluation.
    seed: int = 0
    # Rollouts per setting (--quick: QUICK_ROLLOUTS).
    rollouts: int = 200
    # Changes to the training config below (e.g. {"optim": {"steps": 500}}), applied with `merge`.
    train_overrides: dict[str, Any] = field(default_factory=dict)
    settings: tuple[DidacticSetting, ...] = (
        DidacticSetting(0.0, "sample"),
        DidacticSetting(0.0, "softmax"),
        DidacticSetting(5.0, "argmin"),
    )

    def train_config(self, dataset: str) -> TrainConfig:
        """The cpu preset as `trainer fit` uses it (trainer/config.py says why each value is what it is), with the
        figure's cumulative return; a new object each call (the caller's config is never changed)."""
        base = merge(
            preset("cpu"),
            {
                "algo": "irvs",
                "dataset": dataset,
                "seed": self.seed,
                "threads": 1,
                "log_every": 25,
                "data": {"return_definition": "cumulative"},
            },
        )
        return merge(base, self.train_overrides) if self.train_overrides else base


# --quick: the same training run (reused when present), fewer rollouts; results beside the full ones.
QUICK_ROLLOUTS = 50


def run_didactic(
    work: Path, docs_dir: Path, config: DidacticConfig, *, progress: bool = True, command: str = ""
) -> dict[str, Any]:
    """Data, the (cached) training run, rollouts and panels; writes `docs_dir/didactic.json` and the PNGs."""
    work, docs_dir = Path(work), Path(docs_dir)
    work.mkdir(parents=True, exist_ok=True)
    docs_dir.mkdir(parents=True, exist_ok=True)
    clock = Clock()
    started = time.perf_counter()
    data_dir = work / f"data-e{config.episodes}-s{config.seed}"
    stamp = data_dir / "complete.json"
    with clock.phase("datagen"):
        if not stamp.is_file():
            path = generate_didactic(
                str(data_dir), episodes=config.episodes, seed=config.seed, progress=progress
            )
            save_results(stamp, {"path": str(path)})
        data_path = json.loads(stamp.read_text())["path"]
    train_config = config.train_config(str(data_path))
    run_dir = run_dir_for(train_config, work, "didactic")
    with clock.phase("train"):
        fit_seconds = cached_fit(train_config, run_dir, progress=progress)
    with clock.phase("evaluate"):
        results = evaluate_didactic(load_policy(run_dir), config, docs_dir, progress=progress)
    results["command"] = command
    results["fit_seconds"] = fit_seconds
    results["total_seconds"] = time.perf_counter() - started
    results["timings"] = clock.snapshot()
    results["machine"] = machine()
    save_results(docs_dir / "didactic.json", results)
    return results


def evaluate_didactic(
    policy: TrainedPolicy, config: DidacticConfig, docs_dir: Path, *, progress: bool = True
) -> dict[str, Any]:
    """Rollouts and Figure 2 panels of every setting for a trained policy."""
    train_config = policy.config
    results: dict[str, Any] = {
        "config": {
            "episodes": config.episodes,
            "seed": config.seed,
            "rollouts": config.rollouts,
            "train": train_config.to_dict(),
            "settings": [asdict(x) for x in config.settings],
        },
        "settings": [],
    }
    for setting in config.settings:
        report = evaluate(
            policy,
            episodes=config.rollouts,
            seed=10_000 + config.seed,
            parallel=config.rollouts,
            progress=progress,
            eta_inv=setting.eta_inv,
            select=setting.select,
        )
        goals = np.array([r.outcome if r.outcome is not None else -1 for r in report.results])
        fractions = {name: float(np.mean(goals == i)) for i, name in enumerate(GOAL_NAMES)}
        fractions["none"] = float(np.mean(goals < 0))
        tag = f"eta{setting.eta_inv:g}_{setting.select}"
        panels = plot_panels(policy, setting, docs_dir / f"didactic_{tag}.png")
        results["settings"].append(
            {
                **asdict(setting),
                "goal_fractions": fractions,
                "mean_return": report.mean_return,
                "mean_steps": report.mean_steps,
                "p_return_at_s0": panels,
                "figure": f"didactic_{tag}.png",
            }
        )
    plot_learning_curve(policy.run_dir / "metrics.jsonl", docs_dir / "didactic_learning_curve.png")
    results["diagnostics"] = diagnose(policy, states=1000, seed=config.seed)
    plot_energy_over_return(
        {"IRvS": results["diagnostics"]["energy_over_return"]},
        docs_dir / "didactic_energy_over_G.png",
        title="E(s, a_data, G) over G at 4 dataset states (dotted: their data G)",
    )
    return results


# ------------------------------------------------------------------------------------------------ model grids
def _grid_energy(policy: TrainedPolicy, s0: np.ndarray, n_action: int = 61, n_return: int = 81):
    """Energy over a grid of (a_x, a_y, G) in the normalised box at state s0: returns (ax, ay, g, E[ax, ay, g])."""
    spec = policy.config.inference
    low, high = spec.box
    ax = np.linspace(low, high, n_action)
    gs = np.linspace(*spec.return_box, n_return)
    mesh = np.stack(np.meshgrid(ax, ax, gs, indexing="ij"), axis=-1).reshape(1, -1, 3).astype(np.float32)
    net = policy.algorithm.net  # type: ignore[attr-defined]
    with torch.no_grad():
        feat = net.encode_obs(torch.as_tensor(s0[None], dtype=torch.float32))
        energy = net.energy(feat, torch.as_tensor(mesh)).numpy().reshape(n_action, n_action, n_return)
    return ax, ax, gs, energy


def _tilted_density(energy: np.ndarray, gs: np.ndarray, eta_inv: float) -> np.ndarray:
    logits = -energy + eta_inv * gs[None, None, :]
    p = np.exp(logits - logits.max())
    return p / p.sum()


def plot_panels(policy: TrainedPolicy, setting: DidacticSetting, path: Path) -> dict[str, list[float]]:
    """Figure 2 (i) policy over the room, (ii) p(G | s0) tilted, (iii) joint over (action angle, G)."""
    plt = pyplot()

    norm = policy.normalization
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6))

    # (i) the policy: the selected action at a grid of states (one batched sampler call).
    xs = np.linspace(-0.9, 0.9, 13)
    states = np.stack(np.meshgrid(xs, xs, indexing="xy"), axis=-1).reshape(-1, 2).astype(np.float32)
    spec = policy.config.inference.replace(eta_inv=setting.eta_inv, select=setting.select)
    gen = torch.Generator().manual_seed(0)
    out = policy.algorithm.act(torch.as_tensor(states), spec, gen)
    actions = norm.denormalize_action(out.action.numpy())
    rets = norm.denormalize_return(out.ret.numpy())
    ax = axes[0]
    quiver = ax.quiver(
        states[:, 0], states[:, 1], actions[:, 0], actions[:, 1], rets, cmap="viridis", clim=(-1, 1)
    )
    fig.colorbar(quiver, ax=ax, label="predicted G")
    for (gx, gy), reward in zip(GOALS, GOAL_REWARDS, strict=True):
        ax.add_patch(plt.Circle((gx, gy), 0.15, color="tab:red" if reward < 0 else "tab:green", alpha=0.4))
        ax.annotate(f"{reward:+g}", (gx * 0.82, gy * 0.82), ha="center", va="center", fontsize=11)
    ax.add_patch(plt.Rectangle((-0.1, -0.1), 0.2, 0.2, fill=False, ls="--", color="k"))
    ax.set(xlim=(-1.05, 1.05), ylim=(-1.05, 1.05), aspect="equal", title=f"(i) policy, {setting.select}")

    # (ii) and (iii) at s0 = origin: what the sampler draws (4096 chains run under this setting's tilt, each
    # weighted by softmax(-(E - eta_inv G)) at its start for `sample`, at its end otherwise: the law of one draw
    # of the rule, or of argmin's softmax relaxation), and as a reference line the model's own density
    # exp(-E + eta_inv G) on a grid, marginalised.
    s0 = np.zeros(2, dtype=np.float32)
    chain_spec = policy.config.inference.replace(num_samples=4096, eta_inv=setting.eta_inv)
    start: list[tuple[torch.Tensor, torch.Tensor]] = []
    y_end, energy_chains = policy.algorithm.sample_chains(  # type: ignore[attr-defined]
        torch.as_tensor(s0[None]), chain_spec, torch.Generator().manual_seed(1), start=start
    )
    weigh_y, weigh_e = (start[0][0], start[0][1]) if setting.select == "sample" else (y_end, energy_chains)
    weights = torch.softmax(-(weigh_e[0] - setting.eta_inv * weigh_y[0, :, -1]).double(), 0).numpy()
    y = y_end[0].numpy()
    g_samples = norm.denormalize_return(y[:, -1])
    a_samples = norm.denormalize_action(y[:, :2])
    bins_g = np.linspace(-1.1, 1.1, 45)
    axes[1].hist(
        g_samples,
        bins=bins_g,
        weights=weights,
        density=True,
        color="tab:blue",
        alpha=0.7,
        label=f"sampler (chains weighted at their {'starts' if setting.select == 'sample' else 'ends'})",
    )
    a1, a2, gs, energy = _grid_energy(policy, s0)
    density = _tilted_density(energy, gs, setting.eta_inv)
    g_raw = norm.denormalize_return(gs)
    p_g = density.sum(axis=(0, 1))
    axes[1].plot(
        g_raw, p_g / (p_g.sum() * np.gradient(g_raw)), color="k", lw=1, label="exp(-E + eta G) on a grid"
    )
    for reward in GOAL_REWARDS:
        axes[1].axvline(reward, color="grey", ls=":", lw=1)
    axes[1].set(xlabel="G (raw)", ylabel="density", title="(ii) p(G | s0)")
    axes[1].legend(fontsize=8)

    angle = np.arctan2(a_samples[:, 1], a_samples[:, 0])
    axes[2].hist2d(
        angle, g_samples, bins=[np.linspace(-np.pi, np.pi, 49), bins_g], weights=weights, cmap="magma"
    )
    axes[2].axvline(np.pi / 4, color="w", ls=":", lw=1)
    axes[2].set(
        xlabel="action angle atan2(dy, dx)", ylabel="G (raw)", title="(iii) p(angle, G | s0), sampler"
    )
    fig.suptitle(f"IRvS, eta_inv = {setting.eta_inv:g}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

    # Sampler mass within 0.125 of each of the four returns, for the claims table.
    mass = {f"{r:+g}": float(weights[np.abs(g_samples - r) <= 0.125].sum()) for r in GOAL_REWARDS}
    grid_mass = {f"{r:+g}": float(p_g[np.abs(g_raw - r) <= 0.125].sum() / p_g.sum()) for r in GOAL_REWARDS}
    return {"mass_near": mass, "grid_mass_near": grid_mass}  # type: ignore[dict-item]


def plot_learning_curve(metrics_file: Path, path: Path) -> None:
    plt = pyplot()

    rows = [json.loads(line) for line in metrics_file.read_text().splitlines() if line.strip()]
    rows = [
        r for r in rows if "infonce" in r
    ]  # not the step-0 line of the learning check (trainer/summary.py)
    steps = [r["step"] for r in rows]
    fig, ax = plt.subplots(1, 3, figsize=(15, 3.6))
    ax[0].plot(steps, [r["infonce"] for r in rows], label="InfoNCE")
    ax[0].plot(steps, [r["grad_penalty"] for r in rows], label="gradient penalty")
    ax[0].set(xlabel="step", title="losses")
    ax[0].legend()
    ax[1].plot(steps, [r["pos_is_lowest"] for r in rows])
    ax[1].set(xlabel="step", title="positive has the lowest energy (of 1 + 8)")
    for key, label in (
        ("grad_norm_pos", "||dE/dy|| at positives"),
        ("grad_norm_neg", "||dE/dy|| at counter-examples"),
        ("energy_range", "energy range per state"),
    ):
        if key in rows[-1]:
            ax[2].plot(steps, [r.get(key, np.nan) for r in rows], label=label)
    ax[2].set(xlabel="step", title="landscape: gradients and energy range")
    ax[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------ the doc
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
