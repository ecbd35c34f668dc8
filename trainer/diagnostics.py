"""Diagnostics of a return-aware model a user can read without the code: does the model's G follow the data's G
at the same states, and how does E change over G at the data's action?

* `return_agreement`: at dataset states, the G the policy picks (IRvS: the chosen chain's G at eta_inv = 0, the
  mode of p(a, G | s); RvS: argmax p(G | s)) against the G recorded in the data at those states (Pearson
  correlation, both normalised). A correlation near 0 means the model's G ignores the state: the tilt then moves
  every state the same way.
* `energy_over_return`: E(s, a_data, G) over a grid of G in [-1, 1] for a few dataset states; `plot_energy_over_return`
  draws it. A flat curve is a landscape the tilt cannot use.
* `action_error`: at dataset states, the mean squared error of the model's action (eta_inv = 0) against the data's,
  in normalised action units, overall and per coordinate: how closely the model clones the demonstrator where the
  data is, whatever the rollouts then do off it.

* `minimum_check` (energy models): at dataset states, the energy of the data's action (at its best G on a grid,
  IRvS) above the sampler's pick. InfoNCE's E is -log p(y | s) up to a constant per state, so the gap is in nats:
  a model that has the data's noise right (Gaussian, D coordinates) puts the noisy data action about D/2 nats above
  its mode, and its pick below the data's action in nearly every state; a gap near 0 is a landscape flatter than
  the data's noise, whose argmin wanders.

`python -m trainer.diagnostics --runs RUN ...` prints the last three for saved runs (e.g. an energy model beside BC on
the same data).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trainer.algos.ebm import EnergyPolicy
from trainer.config import DataConfig
from trainer.data.loaders import load_offline_dataset
from trainer.data.transitions import Transitions, build_transitions
from trainer.figures import pyplot
from trainer.run import TrainedPolicy, load_policy


def dataset_sample(policy: TrainedPolicy, states: int, seed: int = 0) -> Transitions:
    """`states` transitions drawn (seeded) from the run's dataset, actions and returns normalised as in training."""
    data = build_transitions(load_offline_dataset(policy.config.dataset), policy.config.data)
    index = torch.randperm(len(data), generator=torch.Generator().manual_seed(seed))[:states]
    return Transitions(
        obs=data.obs[index],
        actions=data.actions[index],
        returns=data.returns[index],
        normalization=data.normalization,
        horizon=data.horizon,
    )


@torch.no_grad()
def return_agreement(policy: TrainedPolicy, sample: Transitions, seed: int = 0) -> dict[str, Any]:
    """Correlation of the model's G (eta_inv = 0) with the data's G at the same states; None for models
    without a return."""
    if not policy.algorithm.uses_return or policy.config.algo == "rvs-target":
        return {"correlation": None}
    spec = policy.config.inference.replace(eta_inv=0.0, select="argmin")
    out = policy.algorithm.act(sample.obs, spec, torch.Generator().manual_seed(seed))
    chosen = out.ret.numpy().astype(np.float64)
    data = sample.returns[:, 0].numpy().astype(np.float64)
    corr = float(np.corrcoef(chosen, data)[0, 1]) if chosen.std() > 0 and data.std() > 0 else 0.0
    return {
        "correlation": corr,
        "states": len(chosen),
        "model_mean": float(chosen.mean()),
        "model_std": float(chosen.std()),
        "data_mean": float(data.mean()),
        "data_std": float(data.std()),
    }


@torch.no_grad()
def energy_over_return(
    policy: TrainedPolicy, sample: Transitions, states: int = 4, points: int = 101
) -> dict[str, Any]:
    """E(s, a_data, G) for G on `points` values in [-1, 1], at the first `states` states of `sample`."""
    if not isinstance(policy.algorithm, EnergyPolicy) or not policy.algorithm.uses_return:
        return {}
    net = policy.algorithm.net
    grid = torch.linspace(-1.0, 1.0, points)
    obs, action = sample.obs[:states], sample.actions[:states]
    y = torch.cat(
        [action.unsqueeze(1).expand(-1, points, -1), grid.view(1, points, 1).expand(len(obs), -1, -1)], dim=2
    )
    energy, _ = net.energy_and_grad(net.encode_obs(obs), y)
    energy = energy.numpy()
    return {
        "G": grid.tolist(),
        "energy": energy.tolist(),
        "data_G": sample.returns[:states, 0].tolist(),
        # How much E moves over the whole G range at the data action (0: the tilt has nothing to act on).
        "range": [float(e.max() - e.min()) for e in energy],
    }


def plot_energy_over_return(curves: dict[str, dict[str, Any]], path: Path, title: str = "") -> Path:
    """One panel per model: E(s, a_data, G) - min over G, a line per state, the data's G marked."""
    plt = pyplot()

    shown = {name: c for name, c in curves.items() if c}
    fig, axes = plt.subplots(1, max(1, len(shown)), figsize=(4.2 * max(1, len(shown)), 3.4), squeeze=False)
    for ax, (name, c) in zip(axes[0], shown.items(), strict=False):
        grid = np.array(c["G"])
        for k, (energy, g) in enumerate(zip(c["energy"], c["data_G"], strict=True)):
            e = np.array(energy)
            (line,) = ax.plot(grid, e - e.min(), lw=1.2, label=f"state {k + 1}")
            ax.axvline(g, color=line.get_color(), ls=":", lw=0.8)
        ax.set(title=name, xlabel="normalised G", ylabel="E(s, a_data, G) - min")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


@torch.no_grad()
def action_error(
    policy: TrainedPolicy, sample: Transitions, seed: int = 0, **settings: Any
) -> dict[str, Any]:
    """Mean squared error of the model's actions at `sample`'s states against the data's (normalised units), at
    eta_inv = 0 (an energy model's argmin over its chains: the mode of p(a, G | s)). `settings`: SamplerSpec
    fields over the run's inference ones (e.g. num_samples, steps)."""
    spec = policy.config.inference.replace(**{**settings, "eta_inv": 0.0})
    out = policy.algorithm.act(sample.obs, spec, torch.Generator().manual_seed(seed))
    error = (out.action - sample.actions).pow(2)
    return {
        "mse": float(error.mean()),
        "per_coordinate": [float(v) for v in error.mean(dim=0)],
        "states": len(error),
        "sampler": {"num_samples": spec.num_samples, "steps": spec.steps},
    }


@torch.no_grad()
def minimum_check(
    policy: TrainedPolicy, sample: Transitions, seed: int = 0, grid: int = 81
) -> dict[str, Any]:
    """Energy of the sampler's pick (eta_inv = 0) against the data's action's at the same states: the share of
    states where the pick is lower, and the mean gap E(pick) - E(data) (nats; about -D/2 for a model of the
    data's Gaussian noise in D coordinates); None for models without an energy."""
    algorithm = policy.algorithm
    if not isinstance(algorithm, EnergyPolicy):
        return {"pick_below_data": None}
    spec = policy.config.inference.replace(eta_inv=0.0, select="argmin")
    out = algorithm.act(sample.obs, spec, torch.Generator().manual_seed(seed))
    feat = algorithm.net.encode_obs(sample.obs)
    actions = sample.actions.unsqueeze(1)
    if algorithm.uses_return:
        g = torch.linspace(-1.0, 1.0, grid).view(1, grid, 1).expand(len(actions), grid, 1)
        data_y = torch.cat([actions.expand(-1, grid, -1), g], dim=-1)
    else:
        data_y = actions
    data_energy = algorithm.net.energy(feat, data_y).amin(dim=1)
    gap = out.energy - data_energy
    return {"pick_below_data": float((gap < 0).float().mean()), "mean_gap": float(gap.mean())}


def diagnose(
    policy: TrainedPolicy, states: int = 1000, seed: int = 0, sampler: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The diagnostics on `states` dataset states (the energy curves on the first 4); `sampler`: the action
    error's SamplerSpec overrides."""
    sample = dataset_sample(policy, states, seed)
    return {
        "return_agreement": return_agreement(policy, sample, seed),
        "energy_over_return": energy_over_return(policy, sample),
        "action_error": action_error(policy, sample, seed, **(sampler or {})),
    }


def return_scaling_summary(source: str, **data: Any) -> dict[str, Any]:
    """Normalised returns of a dataset under each `DataConfig.return_scaling`: mean, quartiles and the share
    of transitions within 0.1 of either end of [-1, 1] (where the tilt has no room)."""
    dataset = load_offline_dataset(source)
    out: dict[str, Any] = {"dataset_id": dataset.dataset_id}
    for scaling in ("minmax", "percentile"):
        g = build_transitions(dataset, DataConfig(return_scaling=scaling, **data)).returns[:, 0].numpy()
        q1, q2, q3 = np.percentile(g, [25, 50, 75])
        out[scaling] = {
            "mean": float(g.mean()),
            "q25": float(q1),
            "median": float(q2),
            "q75": float(q3),
            "near_ends": float(np.mean(np.abs(g) >= 0.9)),
        }
    return out


def runs_table(runs: list[Path], states: int, seed: int, sampler: dict[str, Any]) -> tuple[list[str], dict]:
    """Action error and return agreement of saved runs, each on `states` states of its own dataset."""
    rows = [
        "| run | algo | steps | action MSE | G correlation | pick below the data's action in energy |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    payload: dict[str, Any] = {}
    for run in runs:
        policy = load_policy(run)
        sample = dataset_sample(policy, states, seed)
        error = action_error(policy, sample, seed, **sampler)
        corr = return_agreement(policy, sample, seed)["correlation"]
        minimum = minimum_check(policy, sample, seed)
        payload[str(run)] = {
            "algo": policy.config.algo,
            "step": policy.step,
            "action_error": error,
            "correlation": corr,
            "minimum": minimum,
        }
        shown = "-" if corr is None else f"{corr:+.2f}"
        below = minimum["pick_below_data"]
        below_shown = "-" if below is None else f"{below:.0%} (gap {minimum['mean_gap']:+.2f})"
        rows.append(
            f"| `{run}` | {policy.config.algo} | {policy.step:,} | {error['mse']:.4f} | {shown} | {below_shown} |"
        )
    return rows, payload


def main(argv: list[str] | None = None) -> int:
    """`python -m trainer.diagnostics DATASET ...`: the return-scaling table of each dataset (markdown);
    `--runs RUN ...`: the action error and return agreement of saved runs."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    parser.add_argument("datasets", nargs="*", help="Minari ids or folders, or D4RL-style HDF5 files")
    parser.add_argument(
        "--runs", nargs="+", type=Path, default=[], help="saved run folders (trainer fit --out)"
    )
    parser.add_argument("--states", type=int, default=500, help="dataset states per run (default 500)")
    parser.add_argument(
        "--num-samples", type=int, help="inference chains for the action error (default: the run's)"
    )
    parser.add_argument("--steps", type=int, help="Langevin steps for the action error (default: the run's)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="also write the numbers here")
    args = parser.parse_args(argv)
    if not args.datasets and not args.runs:
        parser.error("give datasets, --runs, or both")
    payload: dict[str, Any] = {}
    if args.datasets:
        rows = []
        for source in args.datasets:
            payload[source] = summary = return_scaling_summary(source)
            for scaling in ("minmax", "percentile"):
                s = summary[scaling]
                rows.append(
                    f"| `{summary['dataset_id']}` | {scaling} | {s['mean']:+.2f} | {s['q25']:+.2f} / "
                    f"{s['median']:+.2f} / {s['q75']:+.2f} | {s['near_ends']:.0%} |"
                )
        print("| dataset | return_scaling | mean G | quartiles | within 0.1 of -1 or 1 |")
        print("| --- | --- | --- | --- | --- |")
        print("\n".join(rows))
    if args.runs:
        sampler = {
            k: v for k, v in (("num_samples", args.num_samples), ("steps", args.steps)) if v is not None
        }
        table, payload["runs"] = runs_table(args.runs, args.states, args.seed, sampler)
        print("\n".join(table))
    if args.json:
        args.json.write_text(json.dumps(payload, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
