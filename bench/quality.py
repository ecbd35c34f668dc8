"""Quality at equal cost: rollout success against actions/s for precision x Langevin steps x chains, on a trained
energy model, so "N x more actions/s at the same success" is read off one table.

    python -m bench.quality --model didactic.onnx --eta-inv 5 --episodes 200 --json bench/results/quality.json

For each precision (fp32, bf16, int8: `service.model.load_model(precision=...)`, as `irvs-service --precision`
serves it) and each (steps, chains), `clients.rollout.run_episodes` rolls out --episodes episodes of the card's
environment (env seeds from --seed on, every episode in lockstep: one sampler call per env step for all live
ones), with the same per-call seeds for every precision. Success is the environment's own rule; its standard
error is sqrt(p (1 - p) / n). Actions/s is measured apart, on --rate-batch states per call, all configurations
taking turns in rounds (best of the rounds), since the machine is shared.
"""

from __future__ import annotations

import argparse
import itertools
import math
import time
from pathlib import Path

import numpy as np

from bench.common import cpu_flags, machine, print_table, write_json
from clients.local import LocalPolicy
from clients.rollout import RolloutSettings, run_episodes


def _ints(text: str) -> list[int]:
    return [int(x) for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.quality", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--model", type=Path, required=True, help="exported energy model with an env_id in its card"
    )
    parser.add_argument("--precisions", default="fp32,bf16,int8")
    parser.add_argument("--steps", default="5,10,25,50", help="comma-separated Langevin step counts")
    parser.add_argument("--chains", default="8,32", help="comma-separated chain counts")
    parser.add_argument("--eta-inv", type=float, default=None, help="tilt (default: the card's)")
    parser.add_argument("--select", default=None, choices=["argmin", "softmax"])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=10_000, help="first env seed (apart from training seeds)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rate-batch", type=int, default=16, help="states per call when timing actions/s")
    parser.add_argument("--rate-rounds", type=int, default=3)
    parser.add_argument("--json", type=Path, default=Path("bench/results/quality.json"))
    args = parser.parse_args(argv)

    precisions = [p.strip() for p in args.precisions.split(",") if p.strip()]
    grid = list(itertools.product(_ints(args.steps), _ints(args.chains)))
    policies = {p: LocalPolicy(args.model, threads=args.threads, precision=p) for p in precisions}
    served = {p: pol._sampler.model.precision for p, pol in policies.items()}
    for p, pol in policies.items():
        print(f"{p}: {pol._sampler.model.precision_reason}")
    card = policies[precisions[0]].card()
    env_id = card.get("env_id")
    if not env_id:
        raise SystemExit(f"{args.model} records no env_id: nothing to roll out")
    settings = {"eta_inv": args.eta_inv, "select": args.select}

    # Actions/s: every (precision, steps, chains) on the same states, taking turns.
    rng = np.random.default_rng(0)
    mean, std = np.asarray(card["obs_mean"]), np.asarray(card["obs_std"])
    obs = (mean + std * rng.standard_normal((args.rate_batch, len(mean)))).astype(np.float32)
    best: dict[tuple[str, int, int], float] = {}
    for _ in range(args.rate_rounds):
        for p, (steps, chains) in itertools.product(precisions, grid):
            sampler = policies[p]._sampler
            spec = sampler.default_spec.replace(steps=steps, num_samples=chains, eta_inv=args.eta_inv)
            start = time.perf_counter()
            sampler.sample(obs, spec, seed=0)
            elapsed = time.perf_counter() - start
            best[p, steps, chains] = min(best.get((p, steps, chains), math.inf), elapsed)

    rows, results = [], []
    for steps, chains in grid:
        for p in precisions:
            rollout = RolloutSettings(
                episodes=args.episodes, seed=args.seed, parallel=args.episodes, progress=False,
                sampler={"steps": steps, "num_samples": chains, **settings},
            )  # fmt: skip
            report = run_episodes(policies[p], env_id, card, rollout)
            rate = args.rate_batch / best[p, steps, chains]
            success = report.success_rate
            se = math.sqrt(max(success * (1 - success), 0.0) / args.episodes)
            results.append(
                {"precision": p, "served": served[p], "steps": steps, "chains": chains, "success": success,
                 "success_se": se, "mean_return": report.mean_return, "actions_per_s": rate}
            )  # fmt: skip
            rows.append([p, steps, chains, success, se, report.mean_return, rate])
    # Ratios against fp32 at the same (steps, chains).
    ref = {(r["steps"], r["chains"]): r for r in results if r["precision"] == "fp32"}
    for r in results:
        base = ref.get((r["steps"], r["chains"]))
        if base is not None:
            r["rate_ratio_to_fp32"] = r["actions_per_s"] / base["actions_per_s"]
            r["success_delta_in_se"] = (r["success"] - base["success"]) / max(
                math.hypot(r["success_se"], base["success_se"]), 1e-12
            )
    for row, r in zip(rows, results, strict=True):
        row.extend([r.get("rate_ratio_to_fp32", float("nan")), r.get("success_delta_in_se", float("nan"))])

    flags = cpu_flags()
    print(
        f"\n{args.model.name}: {env_id}, {args.episodes} episodes from seed {args.seed}, eta_inv "
        f"{args.eta_inv if args.eta_inv is not None else 'card'}; actions/s on {args.rate_batch} states per call, "
        f"{args.threads} threads, best of {args.rate_rounds} rounds; CPU flags: {' '.join(flags) or 'none'}"
    )
    print_table(
        [
            "precision",
            "steps",
            "chains",
            "success",
            "se",
            "return",
            "act/s",
            "act/s / fp32",
            "d success / se",
        ],
        rows,
    )
    write_json(
        args.json,
        {
            "benchmark": "quality",
            "machine": {**machine(), "cpu_flags": flags},
            "model": str(args.model),
            "env_id": env_id,
            "card_width": card.get("width"),
            "card_depth": card.get("depth"),
            "episodes": args.episodes,
            "seed": args.seed,
            "eta_inv": args.eta_inv,
            "threads": args.threads,
            "rate_batch": args.rate_batch,
            "served": served,
            "results": results,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
