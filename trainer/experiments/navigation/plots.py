"""The navigation figures: the roll-outs near a discontinuity (paper Figure 4b) and the success rates against
epsilon, D and delta (Figure 4c)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from clients.envs import LEFTMOST_GOAL, make_env
from trainer.datagen.leftmost import LeftmostSpec
from trainer.evaluate import act_raw, policy_spec
from trainer.experiments.navigation.configuration import LABELS
from trainer.experiments.navigation.protocol import Navigation
from trainer.figures import pyplot
from trainer.run import TrainedPolicy


def rollout_paths(
    policy: TrainedPolicy, goals: np.ndarray, starts: np.ndarray, eta_inv: float | None, seed: int
) -> np.ndarray:
    """Positions [starts, horizon + 1, D] of lockstep roll-outs from given starts towards fixed goals; an episode
    that reaches a goal stays there."""
    env = make_env(LEFTMOST_GOAL, **policy.dataset.env_kwargs)
    horizon = int(env.spec.max_episode_steps) if env.spec and env.spec.max_episode_steps else 5
    envs = [make_env(LEFTMOST_GOAL, **policy.dataset.env_kwargs) for _ in starts]
    obs = np.stack(
        [
            e.reset(seed=seed + i, options={"position": s, "goals": goals})[0]
            for i, (e, s) in enumerate(zip(envs, starts, strict=True))
        ]
    )
    dim = starts.shape[1]
    paths = [obs[:, :dim].copy()]
    alive = np.ones(len(starts), dtype=bool)
    spec = policy_spec(policy, eta_inv=eta_inv)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(horizon):
        actions, _ = act_raw(policy, obs, spec, generator)
        for i, e in enumerate(envs):
            if alive[i]:
                obs[i], _, terminated, truncated, _ = e.step(actions[i])
                alive[i] = not (terminated or truncated)
        paths.append(obs[:, :dim].copy())
    for e in [env, *envs]:
        e.close()
    return np.stack(paths, axis=1)


def plot_trajectories(nav: Navigation, path: Path) -> dict[str, Any]:
    """Paper Figure 4b: IRvS and RvS from the same starts towards two goals a hair apart in x (delta = 1e-4)."""
    plt = pyplot()

    config = nav.config
    spec = LeftmostSpec(dim=2, delta=config.trajectory_delta)
    rng = np.random.default_rng(7)
    goals = np.array([[0.02, 0.07], [0.02 + 0.5 * config.trajectory_delta, -0.06]])
    starts = rng.uniform(-1.0, 1.0, size=(config.trajectory_starts, 2))
    shown = [a for a in ("irvs", "rvs") if a in config.algos]
    fig, axes = plt.subplots(1, len(shown), figsize=(6 * len(shown), 5.4), squeeze=False)
    summary: dict[str, Any] = {"goals": goals.tolist(), "leftmost": 0 if goals[0, 0] < goals[1, 0] else 1}
    for ax, algo in zip(axes[0], shown, strict=True):
        policy = nav.policy(spec, algo, config.seeds[0])
        eta = None
        if algo == "irvs":
            eta = nav.choose_eta(spec)["eta_inv"]
        paths = rollout_paths(policy, goals, starts, eta, seed=3_000_000)
        end = paths[:, -1]
        dist = np.linalg.norm(end[:, None, :] - goals[None], axis=2)
        reach = spec.tolerance * np.sqrt(2)
        reached = np.where(dist.min(axis=1) <= reach, dist.argmin(axis=1), -1)
        summary[algo] = {
            "eta_inv": eta if eta is not None else policy.config.inference.eta_inv,
            "reached_goal": reached.tolist(),
            "end_positions": end.tolist(),
        }
        for p in paths:
            ax.plot(p[:, 0], p[:, 1], "-o", ms=2.5, lw=0.8, color="tab:blue", alpha=0.6)
        ax.scatter(end[:, 0], end[:, 1], s=18, color="tab:purple", zorder=3, label="end positions")
        for k, g in enumerate(goals):
            is_best = k == summary["leftmost"]
            ax.add_patch(plt.Circle(g, reach, color="tab:green" if is_best else "tab:orange", alpha=0.5))
            ax.annotate(f"goal {k + 1}" + (" (left-most)" if is_best else ""), g + [0.01, 0.012], fontsize=8)
        ax.set(
            xlim=(-0.12, 0.16),
            ylim=(-0.12, 0.14),
            aspect="equal",
            title=f"{LABELS[algo]}: {np.mean(reached >= 0):.0%} reach a goal, "
            f"{np.mean(reached == summary['leftmost']):.0%} the left-most",
        )
        ax.legend(loc="lower right", fontsize=8)
        inset = ax.inset_axes([0.02, 0.6, 0.38, 0.38])
        for p in paths:
            inset.plot(p[:, 0], p[:, 1], lw=0.6, color="tab:blue", alpha=0.6)
        inset.scatter(goals[:, 0], goals[:, 1], s=8, color="tab:green")
        inset.set(xlim=(-1.1, 1.1), ylim=(-1.1, 1.1), xticks=[], yticks=[])
    fig.suptitle(
        f"Roll-outs near a discontinuity (D=2, goals {config.trajectory_delta / 2:g} apart in x; zoom on the goals, "
        "inset: whole paths)"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return summary


def plot_success(results: dict[str, dict[str, Any]], path: Path) -> None:
    """Paper Figure 4c: success rate against epsilon, D and delta (mean +- std over seeds)."""
    plt = pyplot()

    titles = {
        "radius": ("extrapolation: test goal radius epsilon (train 0.1)", None),
        "dim": ("dimension D", 2),
        "delta": ("discontinuity delta (D=2)", 10),
    }
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, (exp, (title, log_base)) in zip(axes, titles.items(), strict=True):
        ax.set(title=title, ylabel="success rate", ylim=(-0.02, 1.02))
        ax.grid(alpha=0.3)
        if exp not in results:
            ax.text(0.5, 0.5, "not run", ha="center", transform=ax.transAxes)
            continue
        res = results[exp]
        rows = res["rows"]
        xs = [r["value"] for r in rows]
        for algo in res["config"]["algos"]:
            mean = np.array([r["algos"][algo]["mean"] for r in rows])
            std = np.array([r["algos"][algo]["std"] for r in rows])
            ax.errorbar(xs, mean, yerr=std, marker="o", capsize=3, label=LABELS[algo])
        if log_base:
            ax.set_xscale("log", base=log_base)
        ax.set_xlabel(f"{len(res['config']['seeds'])} seed(s) x {res['config']['test_episodes']} episodes")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
