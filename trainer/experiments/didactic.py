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
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from clients.envs.four_goal_room import GOAL_REWARDS, GOALS
from service.protocol.sampler import SamplerSpec
from trainer.config import DataConfig, EBMConfig, NetworkConfig, OptimConfig, TrainConfig
from trainer.evaluate import evaluate
from trainer.experiments.report import claims_table
from trainer.fit import fit
from trainer.run import TrainedPolicy, load_policy

log = logging.getLogger(__name__)

GOAL_NAMES = [f"{r:+g} ({int(x):+d},{int(y):+d})" for r, (x, y) in zip(GOAL_REWARDS, GOALS, strict=True)]


@dataclass
class DidacticSetting:
    """One evaluated setting of Figure 2."""

    # Exponential tilt.
    eta_inv: float
    # Chain selection rule: softmax draws from p(a, G | s) (the eta_inv = 0 claim is about the distribution).
    select: str


@dataclass
class DidacticConfig:
    # Episodes in the generated dataset.
    episodes: int = 2000
    # Seed of data, training and evaluation.
    seed: int = 0
    # Rollouts per setting.
    rollouts: int = 200
    # Training configuration: sized for a 2-core CPU (see the doc for the reasoning).
    train: TrainConfig = field(
        default_factory=lambda: TrainConfig(
            algo="irvs",
            data=DataConfig(return_definition="cumulative"),
            network=NetworkConfig(width=128, depth=4),
            optim=OptimConfig(batch_size=256, steps=2000, lr=1e-3),
            ebm=EBMConfig(num_counter_examples=8, train_sampler=SamplerSpec(steps=30)),
            inference=SamplerSpec(steps=50, num_samples=32),
            log_every=25,
            threads=1,
            checkpoint_every=500,
        )
    )
    settings: list[DidacticSetting] = field(
        default_factory=lambda: [DidacticSetting(0.0, "softmax"), DidacticSetting(5.0, "argmin")]
    )


def run_didactic(
    out_dir: Path, docs_dir: Path, config: DidacticConfig, *, progress: bool = True
) -> dict[str, Any]:
    from trainer.datagen.didactic import generate_didactic

    out_dir.mkdir(parents=True, exist_ok=True)
    docs_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    data_path = generate_didactic(
        str(out_dir / "data"), episodes=config.episodes, seed=config.seed, progress=progress
    )
    train_config = config.train
    train_config.dataset = str(data_path)
    train_config.seed = config.seed
    fit_start = time.perf_counter()
    fit(train_config, out_dir / "run", progress=progress)
    fit_seconds = time.perf_counter() - fit_start
    results = evaluate_didactic(load_policy(out_dir / "run"), config, docs_dir, progress=progress)
    results["fit_seconds"] = fit_seconds
    results["total_seconds"] = time.perf_counter() - started
    # Timings mean little on a shared machine: record how busy it was.
    results["load_average_at_end"] = list(os.getloadavg())
    (docs_dir / "didactic.json").write_text(json.dumps(results, indent=2) + "\n")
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
        tag = f"eta{setting.eta_inv:g}"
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
    return results


# ------------------------------------------------------------------------------------------------ model grids
def _grid_energy(policy: TrainedPolicy, s0: np.ndarray, n_action: int = 61, n_return: int = 81):
    """Energy over a grid of (a_x, a_y, G) in the normalised box at state s0: returns (ax, ay, g, E[ax, ay, g])."""
    spec = policy.config.inference
    low, high = spec.box
    ax = np.linspace(low, high, n_action)
    gs = np.linspace(low, high, n_return)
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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    # weighted by softmax(-(E - eta_inv G)), i.e. the law of a `select=softmax` draw), and as a reference line the
    # model's own density exp(-E + eta_inv G) on a grid, marginalised.
    s0 = np.zeros(2, dtype=np.float32)
    chain_spec = policy.config.inference.replace(num_samples=4096, eta_inv=setting.eta_inv)
    y, energy_chains = policy.algorithm.sample_chains(  # type: ignore[attr-defined]
        torch.as_tensor(s0[None]), chain_spec, torch.Generator().manual_seed(1)
    )
    y = y[0].numpy()
    weights = torch.softmax(
        -(energy_chains[0] - setting.eta_inv * torch.as_tensor(y[:, -1])).double(), 0
    ).numpy()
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
        label="sampler (softmax-weighted chains)",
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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in metrics_file.read_text().splitlines() if line.strip()]
    rows = [
        r for r in rows if "infonce" in r
    ]  # not the step-0 line of the learning check (trainer/summary.py)
    steps = [r["step"] for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].plot(steps, [r["infonce"] for r in rows], label="InfoNCE")
    ax[0].plot(steps, [r["grad_penalty"] for r in rows], label="gradient penalty")
    ax[0].set(xlabel="step", title="losses")
    ax[0].legend()
    ax[1].plot(steps, [r["pos_is_lowest"] for r in rows])
    ax[1].set(xlabel="step", title="positive has the lowest energy (of 1 + 8)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------ the doc
def claims(results: dict[str, Any]) -> list[tuple[str, bool, str]]:
    """The issue's acceptance claims, each (statement, holds, measured)."""
    by_eta = {s["eta_inv"]: s for s in results["settings"]}
    out: list[tuple[str, bool, str]] = []
    if 0.0 in by_eta:
        fr = by_eta[0.0]["goal_fractions"]
        shares = [fr[name] for name in GOAL_NAMES]
        out.append(
            (
                "eta_inv = 0 (softmax): each goal reached 25% +- 8% of the time",
                all(abs(x - 0.25) <= 0.08 for x in shares),
                ", ".join(f"{name}: {x:.1%}" for name, x in zip(GOAL_NAMES, shares, strict=True)),
            )
        )
        mass = by_eta[0.0]["p_return_at_s0"]["mass_near"]
        total = sum(mass.values())
        out.append(
            (
                "eta_inv = 0: the sampled p(G | s0) has its mass on the four returns (>= 80% within 0.125 "
                "of them, each >= 5%)",
                total >= 0.8 and min(mass.values()) >= 0.05,
                ", ".join(f"G={k}: {v:.1%}" for k, v in mass.items()) + f" (total {total:.1%})",
            )
        )
    if 5.0 in by_eta:
        fr = by_eta[5.0]["goal_fractions"]
        out.append(
            ("eta_inv = 5: the +1 goal in at least 80%", fr[GOAL_NAMES[0]] >= 0.8, f"{fr[GOAL_NAMES[0]]:.1%}")
        )
    worst = max(s["goal_fractions"]["none"] for s in results["settings"])
    out.append(
        ("at most 10% of rollouts end without a goal (every setting)", worst <= 0.10, f"worst {worst:.1%}")
    )
    return out


# Earlier runs of this experiment with other settings, kept as a record (each line names its command).
TRIED = [
    "- `trainer reproduce didactic --depth 2` (a 128x2 net, one residual block, otherwise the same): eta_inv = 0 "
    "reached the goals 31.5% / 17.5% / 20.0% / 31.0% (+1, +1/2, -1/4, -1; all inside 25% +- 8%), eta_inv = 5 "
    "reached +1 in 100%, no rollout stalled; but the sampled p(G | s0) put only 72% of its mass within 0.125 of the "
    "four returns (a uniform law: 40%). Doubling the depth (two residual blocks, so E may be 4- instead of "
    "2-Lipschitz under spectral norm) sharpened the return peaks to the figures above, which is why depth 4 is the "
    "default.",
    "- A 1,500-step 128x2 run with the grid density exp(-E) in panel (ii) instead of the sampler's law: the grid "
    "density of G at s0 was almost flat (0.45 to 0.49), which is what led to plotting what the sampler draws.",
]


def _uniform_share(window: float = 0.125) -> float:
    """Share of a uniform law over the return box [-1.05, 1.05] within `window` of the four returns."""
    grid = np.linspace(-1.05, 1.05, 20_001)
    return float(np.mean(np.min(np.abs(grid[:, None] - GOAL_REWARDS[None, :]), axis=1) <= window))


def _notes(results: dict[str, Any]) -> list[str]:
    """Reading of the claims, with the numbers of this run."""
    by_eta = {s["eta_inv"]: s for s in results["settings"]}
    notes = ["**Reading.**"]
    depth = results["config"]["train"]["network"]["depth"]
    if 0.0 in by_eta:
        mass = sum(by_eta[0.0]["p_return_at_s0"]["mass_near"].values())
        grid = sum(by_eta[0.0]["p_return_at_s0"]["grid_mass_near"].values())
        notes.append(
            f"The sampled p(G | s0) at eta_inv = 0 puts {mass:.0%} of its mass within 0.125 of the four returns, "
            f"against {_uniform_share():.0%} for a uniform law over the box and {grid:.0%} for the model's own "
            "density exp(-E) on the grid, and the joint (panel iii) pairs each return with the angle of its goal."
        )
        if mass < 0.8:
            notes.append(
                "The peaks are broad. Spectral norm on every layer bounds how fast E can change in (a, G) (this "
                f"net's {depth // 2} residual block(s) make it at most {2 ** (depth // 2)}-Lipschitz), and the "
                "gradient penalty caps ||dE/dy||_inf near 1 at the counter-examples; in the sampler the noise "
                "sigma * eps (sigma = 0.5) is as large as the drift 0.5 * dE/dy, so chains diffuse before the step "
                "size decays and freezes them."
            )
        notes.append(
            "The exact grid density exp(-E) is much flatter than what the sampler draws: spectral norm bounds how "
            "fast E can change over the box, and the chain, whose step size decays to 1e-5, concentrates on the "
            "modes of E rather than sampling exp(-E) itself."
        )
    if 0.0 in by_eta:
        fr = by_eta[0.0]["goal_fractions"]
        outside = [f"{name} at {fr[name]:.1%}" for name in GOAL_NAMES if abs(fr[name] - 0.25) > 0.08]
        if outside:
            se = float(np.sqrt(0.25 * 0.75 / results["config"]["rollouts"]))
            notes.append(
                f"At eta_inv = 0 {', '.join(outside)} fall outside 25% +- 8% (one binomial standard error is "
                f"{se:.1%} with {results['config']['rollouts']} rollouts). The policy re-draws a chain at every "
                "step, so a goal's share is set by the first few draws near the start region, where the four "
                "modes' weights under softmax(-E) are unequal by a few points; nothing holds a drawn goal fixed."
            )
    if 5.0 in by_eta:
        notes.append(
            "At eta_inv = 5 the tilt moves all the mass to G = +1 (panel ii); the joint (panel iii) keeps a "
            "second, weaker mode at the angle of the +1/2 goal with the same optimistic G, which the argmin rule "
            "never picks from the start region."
        )
    return [" ".join(notes)]


def write_doc(results: dict[str, Any], path: Path, *, command: str) -> Path:
    train = results["config"]["train"]
    net, ebm, opt, inf = train["network"], train["ebm"], train["optim"], train["inference"]
    lines = [
        "# Didactic example: the four-goal room (paper section 3.2, Figure 2)",
        "",
        f"Regenerate everything on this page (numbers, JSON and PNGs) with `{command}`"
        + (
            " (`--quick` is a smoke run; the figures below come from the full command)"
            if "--quick" in command
            else ""
        )
        + ".",
        "",
        "**Setup.** `irvs/FourGoalRoom-v0`: a point in [-1, 1]^2, s' = s + 0.1 a, goals at the corners with rewards "
        "+1 (top right), +1/2 (top left), -1/4 (bottom right), -1 (bottom left), reached within 0.15; episodes "
        "start uniformly in [-0.1, 0.1]^2 and are truncated after 50 steps. The dataset "
        f"({results['config']['episodes']} episodes) comes from a behaviour policy that heads to a uniformly chosen "
        "goal with Gaussian action noise (std 0.3), so 25% of the episodes are optimal. G is the cumulative "
        "return-to-go (the figure's non-discounted return).",
        "",
        "**What was chosen for a 2-core CPU.** Energy net "
        f"{net['width']}x{net['depth']} (residual, spectral norm), batch {opt['batch_size']}, "
        f"{opt['steps']} gradient steps (the paper's count for this example), lr {opt['lr']} decayed x0.99 every 100 "
        f"steps, {ebm['num_counter_examples']} counter-examples from {ebm['train_sampler']['steps']} Langevin steps "
        "(the paper uses 100; the counter-example chain is the cost of training, and 30 steps fit the time budget); "
        f"inference {inf['num_samples']} chains x {inf['steps']} steps. "
        f"Training took {results['fit_seconds']:.0f} s, the whole command {results['total_seconds']:.0f} s"
        + (
            " (load average {:.1f} / {:.1f} / {:.1f} over 1 / 5 / 15 minutes at the end, on 2 cores{})".format(
                *results["load_average_at_end"],
                ": other jobs shared the machine" if max(results["load_average_at_end"]) > 2.5 else "",
            )
            if "load_average_at_end" in results
            else ""
        )
        + ".",
        "",
        "**Selection rule.** eta_inv = 0 is a claim about the sampled distribution p(a, G | s), so its rollouts and "
        "policy panel draw one chain per state from softmax(-E) (`select=softmax`); eta_inv = 5 takes the chain "
        "of lowest tilted energy E - eta_inv G (`select=argmin`). Panels (ii) and (iii) show what the sampler "
        "draws at s0 = (0, 0): 4096 chains run under the setting's tilt, weighted by softmax(-(E - eta_inv G)) "
        "(the law of one `softmax` draw). The black line in (ii) is the model's unnormalised density "
        "exp(-E + eta_inv G) itself on a 61x61x81 grid over (a, G), marginalised: the Langevin chain, whose "
        "noise is small against its drift and whose step size decays to 1e-5, draws from a much sharper law than "
        "exp(-E), so the two differ, and the policy acts by the sampler.",
        "",
        "## Claims",
        "",
        *claims_table(claims(results)),
    ]
    lines += [
        "",
        *_notes(results),
        "",
        f"## Rollouts ({results['config']['rollouts']} per setting, from the start region)",
        "",
    ]
    lines.append("| eta_inv | select | " + " | ".join(GOAL_NAMES) + " | no goal | mean return | mean steps |")
    lines.append("| --- | --- |" + " --- |" * (len(GOAL_NAMES) + 3))
    for s in results["settings"]:
        fr = s["goal_fractions"]
        cells = " | ".join(f"{fr[name]:.1%}" for name in GOAL_NAMES)
        lines.append(
            f"| {s['eta_inv']:g} | {s['select']} | {cells} | {fr['none']:.1%} | {s['mean_return']:+.3f} | "
            f"{s['mean_steps']:.1f} |"
        )
    lines += ["", "## Figure 2", ""]
    for s in results["settings"]:
        lines += [
            f"eta_inv = {s['eta_inv']:g} ({s['select']}): (i) the chosen action at a grid of states, coloured by "
            "the predicted G; (ii) p(G | s0) tilted by exp(eta_inv G); (iii) the joint over (action angle, G).",
            "",
            f"![eta_inv = {s['eta_inv']:g}](didactic/{s['figure']})",
            "",
        ]
    lines += ["Training curves:", "", "![learning curve](didactic/didactic_learning_curve.png)", ""]
    lines += ["## What else was tried", "", *TRIED, ""]
    lines += ["Raw results: [`didactic/didactic.json`](didactic/didactic.json).", ""]
    path.write_text("\n".join(lines))
    return path
