"""The Figure 2 panels (the policy over the room, p(G | s0), the joint over (action angle, G)), computed exactly from
the model on a grid, and the learning curve."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from clients.envs.four_goal_room import GOAL_REWARDS, GOALS
from trainer.experiments.didactic.configuration import DidacticSetting
from trainer.figures import pyplot
from trainer.run import TrainedPolicy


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
