"""The out-of-distribution flag as the service answers it: how often it is raised on states of the training
distribution (held-out states and the policy's own rollouts: false positives), on far states (true positives),
and on states of other datasets; the energy check's rates at every quantile level the card records.

    python -m bench.ood --model didactic.onnx --held-out ./data/didactic-heldout --rollouts 20 \\
        --json bench/results/ood-didactic.json

The held-out states come from a dataset generated like the training data but with another seed (states the
model never saw, from the same distribution). The rollout states are those the policy itself visits: its own
episodes in the card's environment, at the card's sampler defaults, through `LocalPolicy` (the service's sampler
and rule). Far states are held-out states with one coordinate moved --far-sigmas (card) standard deviations
outside the training range, alternately below and above. The flag is `service.protocol.ood` at irvs-service's
default `--ood-quantile` and `--ood-sigma` unless given. Energies are the chosen action's, as the service answers
them (fp32, the card's sampler defaults), with another sampler seed than the card's. AUROC: the probability that
a random other-dataset state has a higher energy than a random held-out one.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from bench.common import cpu_flags, machine, print_table, write_json
from clients.local import LocalPolicy
from clients.rollout import RolloutSettings, run_episodes
from service.model import read_card
from service.protocol.card import OOD_LEVELS, ModelCard
from service.protocol.ood import OodRule
from service.settings import ServiceSettings
from trainer.data.loaders import load_offline_dataset
from trainer.ood import chosen_energies


def dataset_states(path: str, count: int, seed: int) -> np.ndarray:
    obs = np.concatenate([e.observations for e in load_offline_dataset(path).episodes]).astype(np.float32)
    rng = np.random.default_rng(seed)
    return obs[rng.choice(len(obs), size=min(count, len(obs)), replace=False)]


def far_states(card: ModelCard, states: np.ndarray, sigmas: float, seed: int) -> np.ndarray:
    """`states` with one random coordinate each moved `sigmas` standard deviations outside the training range
    (the card's; from the mean on a card without one), alternately below and above."""
    rule = OodRule.from_card(card, 0.0, 1.0)
    assert rule is not None
    rng = np.random.default_rng(seed)
    out = states.astype(np.float64)
    for row in range(len(out)):
        j = rng.integers(card.obs_dim)
        out[row, j] = rule.high[j] + sigmas * rule.std[j] if row % 2 else rule.low[j] - sigmas * rule.std[j]
    return out


def auroc(negatives: np.ndarray, positives: np.ndarray) -> float:
    """P(positive > negative) + P(equal) / 2, from ranks."""
    scores = np.concatenate([negatives, positives])
    ranks = np.argsort(np.argsort(scores, kind="stable"), kind="stable") + 1.0
    # Average ranks over ties.
    for value in np.unique(scores):
        tied = scores == value
        if tied.sum() > 1:
            ranks[tied] = ranks[tied].mean()
    pos = ranks[len(negatives) :].sum() - len(positives) * (len(positives) + 1) / 2
    return float(pos / (len(positives) * len(negatives)))


class _Recording:
    """LocalPolicy behind the policy interface, remembering every observation it was asked about and its flag."""

    def __init__(self, policy: LocalPolicy) -> None:
        self.policy = policy
        self.obs: list[np.ndarray] = []
        self.ood: list[np.ndarray] = []
        self.energies: list[np.ndarray] = []

    def infer(self, observations: Any, **settings: Any):
        result = self.policy.infer(observations, **settings)
        self.obs.append(np.asarray(observations, dtype=np.float64))
        self.ood.append(np.asarray(result.ood, dtype=bool))
        if result.energies is not None:
            self.energies.append(np.asarray(result.energies, dtype=np.float64))
        return result

    def reset(self) -> None:
        self.policy.reset()


def rollout_states(
    model: Path, card: ModelCard, episodes: int, parallel: int, seed: int, level: float, sigma: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, dict[str, Any]]:
    """The states the policy visits in `episodes` of its own episodes at the card's sampler defaults, the flag
    the service's rule gave each and the chosen action's energy there (None for explicit models); plus the
    episodes' report (success, return)."""
    policy = _Recording(LocalPolicy(model, threads=1, ood_quantile=level, ood_sigma=sigma))
    if not card.env_id:
        raise SystemExit(f"{model} records no environment: pass --rollouts 0")
    report = run_episodes(
        policy,
        card.env_id,
        card.model_dump(mode="json"),
        RolloutSettings(episodes=episodes, seed=seed, parallel=parallel, transport="local", progress=False),
    )
    summary = {
        "episodes": report.episodes,
        "success_rate": report.success_rate,
        "mean_return": report.mean_return,
    }
    energies = np.concatenate(policy.energies) if policy.energies else None
    return np.concatenate(policy.obs), np.concatenate(policy.ood), energies, summary


# Distances (sigmas past the training range) whose exceedance the bench reports: what an --ood-sigma would flag.
BEYOND_SIGMAS = (0.5, 5.0, 10.0, 15.0, 20.0)


def _rates(rule: OodRule, obs: np.ndarray, energies: np.ndarray | None) -> dict[str, Any]:
    """How often the rule flags `obs` at the card's defaults, and by which check; the share of states past each
    of BEYOND_SIGMAS, and the chosen energies' quartiles and 0.9 quantile where given."""
    distance = rule.distance(obs)
    by_obs = distance > rule.sigma if rule.sigma else np.zeros(len(obs), dtype=bool)
    flagged = rule.flags(obs, energies, at_defaults=True)
    extra: dict[str, Any] = {"beyond_sigmas": {f"{s:g}": float((distance > s).mean()) for s in BEYOND_SIGMAS}}
    if energies is not None:
        levels = (0.1, 0.5, 0.9)
        extra["energy_quantiles"] = {
            f"{q:g}": float(v) for q, v in zip(levels, np.quantile(energies, levels), strict=True)
        }
    return {
        **extra,
        "states": len(obs),
        "flagged": float(flagged.mean()),
        "by_observation_check": float(by_obs.mean()),
        "by_energy_check": float((flagged & ~by_obs).mean()),
        "distance_sigmas": {
            "p50": float(np.quantile(distance, 0.5)),
            "p99": float(np.quantile(distance, 0.99)),
            "max": float(distance.max()),
        },
    }


def _energy_levels(card: Any, quantiles: Any, measured: dict, others: dict) -> list[dict[str, Any]]:
    """The energy check alone at each of OOD_LEVELS: its thresholds and rates (printed and returned)."""
    held_e = measured["held-out"][1]
    assert held_e is not None
    rollout_e = measured["rollouts"][1] if "rollouts" in measured else None
    levels: list[dict[str, Any]] = []
    rows = []
    for level in OOD_LEVELS:
        entry = {
            "level": level,
            "upper": quantiles.threshold(level),
            "lower": quantiles.threshold(round(1 - level, 6)) if card.schema_version > 1 else None,
            "false_positive_rate": float(quantiles.flags(held_e, level).mean()),
            "rollouts_flagged": None
            if rollout_e is None
            else float(quantiles.flags(rollout_e, level).mean()),
            "true_positive_rate": {
                path: float(quantiles.flags(measured[path][1], level).mean()) for path in others
            },
        }
        levels.append(entry)
        rows.append(
            [level, entry["lower"], entry["upper"], entry["false_positive_rate"], entry["rollouts_flagged"]]
            + list(entry["true_positive_rate"].values())
        )
    print("the energy check alone (both tails, at the card's defaults):")
    print_table(
        [
            "level",
            "lower",
            "upper",
            "held-out flagged",
            "rollouts flagged",
            *(f"{Path(p).name} flagged" for p in others),
        ],
        rows,
    )
    for path in others:
        print(f"AUROC of the energy, held-out vs {path}: {auroc(held_e, measured[path][1]):.3f}")
    return levels


def _parser() -> argparse.ArgumentParser:
    defaults = ServiceSettings.model_fields
    parser = argparse.ArgumentParser(prog="python -m bench.ood", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--model", type=Path, required=True, help="exported model (energy quantiles optional)"
    )
    parser.add_argument(
        "--held-out", required=True, help="dataset of the training distribution, another seed"
    )
    parser.add_argument(
        "--other", action="append", default=[], help="dataset of another distribution (repeatable)"
    )
    parser.add_argument("--states", type=int, default=1000, help="states drawn from each dataset")
    parser.add_argument(
        "--rollouts",
        type=int,
        default=20,
        help="the policy's own episodes in the card's environment (0: none)",
    )
    parser.add_argument("--parallel", type=int, default=10, help="environments stepping in lockstep")
    parser.add_argument(
        "--far-sigmas", type=float, default=20.0, help="how far outside the training range the far states lie"
    )
    parser.add_argument(
        "--level", type=float, default=defaults["ood_quantile"].default, help="--ood-quantile"
    )
    parser.add_argument("--sigma", type=float, default=defaults["ood_sigma"].default, help="--ood-sigma")
    parser.add_argument("--seed", type=int, default=1, help="seed of the state draws, episodes and sampler")
    parser.add_argument("--json", type=Path, default=Path("bench/results/ood.json"))
    return parser


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)

    card = read_card(onnx.load(str(args.model)), args.model)
    rule = OodRule.from_card(card, args.level, args.sigma)
    if rule is None:
        raise SystemExit("both checks are off (--level 0 --sigma 0): nothing to measure")
    quantiles = card.energy_quantiles
    load_start = os.getloadavg()

    def energies(obs: np.ndarray) -> np.ndarray | None:
        return chosen_energies(args.model, obs, seed=args.seed) if card.is_energy_model else None

    held = dataset_states(args.held_out, args.states, args.seed)
    far = far_states(card, held, args.far_sigmas, args.seed)
    very_far = far_states(card, held[:64], 1e6, args.seed + 1)
    measured = {"held-out": (held, energies(held)), f"far ({args.far_sigmas:g} sigma)": (far, energies(far))}
    measured["very far (1e6 sigma)"] = (very_far, energies(very_far))
    others = {path: dataset_states(path, args.states, args.seed) for path in args.other}
    for path, obs in others.items():
        measured[path] = (obs, energies(obs))
    served = {name: _rates(rule, obs, e) for name, (obs, e) in measured.items()}
    report: dict[str, Any] | None = None
    if args.rollouts:
        obs, flags, rollout_e, report = rollout_states(
            args.model, card, args.rollouts, args.parallel, args.seed, args.level, args.sigma
        )
        measured["rollouts"] = (obs, rollout_e)
        # Flagged as the live answers were (a recomputation could not tell warm or tilted calls apart).
        served["rollouts"] = {**_rates(rule, obs, rollout_e), "flagged": float(flags.mean())}
        served["rollouts"]["by_energy_check"] = (
            float(flags.mean()) - served["rollouts"]["by_observation_check"]
        )
    load_end = os.getloadavg()

    flags = cpu_flags()
    print(
        f"\n{args.model.name} (card schema {card.schema_version}, "
        f"{'observation range' if card.obs_low is not None else 'no observation range: distances from the mean'}"
        f"): the flag at --ood-quantile {args.level:g} --ood-sigma {args.sigma:g}; load average "
        f"{load_start[0]:.1f} -> {load_end[0]:.1f}; CPU flags: {' '.join(flags) or 'none of amx/avx512/avx_vnni'}"
    )
    print_table(
        ["states", "count", "flagged", "by observation", "by energy", "distance p99 (sigma)", "max"],
        [
            [
                name,
                r["states"],
                r["flagged"],
                r["by_observation_check"],
                r["by_energy_check"],
                r["distance_sigmas"]["p99"],
                r["distance_sigmas"]["max"],
            ]
            for name, r in served.items()
        ],
    )
    if report is not None:
        print(
            f"rollouts: {report['episodes']} episodes, success {report['success_rate']:.0%}, "
            f"return {report['mean_return']:.3f}"
        )
    levels = _energy_levels(card, quantiles, measured, others) if quantiles is not None else []
    write_json(
        args.json,
        {
            "benchmark": "ood",
            "machine": {**machine(), "cpu_flags": flags, "load_start": load_start, "load_end": load_end},
            "model": str(args.model),
            "card_schema": card.schema_version,
            "observation_range": card.obs_low is not None,
            "held_out": args.held_out,
            "other": args.other,
            "states": args.states,
            "seed": args.seed,
            "level": args.level,
            "sigma": args.sigma,
            "far_sigmas": args.far_sigmas,
            "served": served,
            "rollouts": report,
            "energy_levels": levels,
            "auroc": {
                path: auroc(measured["held-out"][1], measured[path][1])
                for path in others
                if quantiles is not None
            },
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
