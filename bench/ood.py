"""The out-of-distribution flag on held-out states against states of other datasets: its false and true positive
rates at each quantile level the card records.

    python -m bench.ood --model nav.onnx --held-out ./data/heldout.hdf5 --other ./data/wide.hdf5 \\
        --json bench/results/ood.json

The held-out states come from a dataset generated like the training data but with another seed (states the
model never saw, from the same distribution): the fraction flagged there is the false positive rate. The states
of each --other dataset (same observation space, another distribution) are what the flag should catch: the
fraction flagged there is its true positive rate. Energies are the chosen action's, as the service answers them
(fp32, the card's sampler defaults, `trainer.ood.chosen_energies`), with another sampler seed than the card's.
AUROC: the probability that a random other-dataset state has a higher energy than a random held-out one.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import onnx

from bench.common import cpu_flags, machine, print_table, write_json
from service.model import read_card
from trainer.data.loaders import load_offline_dataset
from trainer.ood import chosen_energies


def dataset_states(path: str, count: int, seed: int) -> np.ndarray:
    obs = np.concatenate([e.observations for e in load_offline_dataset(path).episodes]).astype(np.float32)
    rng = np.random.default_rng(seed)
    return obs[rng.choice(len(obs), size=min(count, len(obs)), replace=False)]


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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.ood", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--model", type=Path, required=True, help="exported energy model with energy quantiles"
    )
    parser.add_argument(
        "--held-out", required=True, help="dataset of the training distribution, another seed"
    )
    parser.add_argument(
        "--other", action="append", required=True, help="dataset of another distribution (repeatable)"
    )
    parser.add_argument("--states", type=int, default=1000, help="states drawn from each dataset")
    parser.add_argument("--seed", type=int, default=1, help="seed of the state draw and the sampler")
    parser.add_argument("--json", type=Path, default=Path("bench/results/ood.json"))
    args = parser.parse_args(argv)

    card = read_card(onnx.load(str(args.model)), args.model)
    quantiles = card.energy_quantiles
    if quantiles is None:
        raise SystemExit(f"{args.model} records no energy quantiles: re-export it with `trainer export`")
    load_start = os.getloadavg()
    held = chosen_energies(args.model, dataset_states(args.held_out, args.states, args.seed), seed=args.seed)
    others = {
        path: chosen_energies(args.model, dataset_states(path, args.states, args.seed), seed=args.seed)
        for path in args.other
    }
    load_end = os.getloadavg()
    levels = [float(level) for level in quantiles.quantiles]
    rows, results = [], []
    for level in levels:
        threshold = quantiles.threshold(level)
        entry = {
            "level": level,
            "threshold": threshold,
            "false_positive_rate": float(np.mean(held > threshold)),
        }
        entry["true_positive_rate"] = {path: float(np.mean(e > threshold)) for path, e in others.items()}
        results.append(entry)
        rows.append([level, threshold, entry["false_positive_rate"], *entry["true_positive_rate"].values()])
    areas = {path: auroc(held, e) for path, e in others.items()}
    flags = cpu_flags()
    print(
        f"\n{args.model.name}: {len(held)} held-out states ({args.held_out}); card quantiles on "
        f"{quantiles.states} training states; load average {load_start[0]:.1f} -> {load_end[0]:.1f}; CPU flags: "
        f"{' '.join(flags) or 'none of amx/avx512/avx_vnni'}"
    )
    print_table(
        ["level", "energy", "false positive rate", *(f"TPR {Path(p).name}" for p in args.other)], rows
    )
    for path, area in areas.items():
        print(f"AUROC held-out vs {path}: {area:.3f}")
    write_json(
        args.json,
        {
            "benchmark": "ood",
            "machine": {**machine(), "cpu_flags": flags, "load_start": load_start, "load_end": load_end},
            "model": str(args.model),
            "held_out": args.held_out,
            "other": args.other,
            "states": args.states,
            "seed": args.seed,
            "held_out_energy_quantiles": {f"{q:g}": float(np.quantile(held, q)) for q in (0.5, 0.9, 0.99)},
            "other_energy_medians": {path: float(np.median(e)) for path, e in others.items()},
            "results": results,
            "auroc": areas,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
