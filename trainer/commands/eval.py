"""`trainer eval`: roll out a trained policy in its environment."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="roll out a trained policy and report return, success and normalised score",
        description="Roll out the policy of a run folder for --episodes episodes (seeds --seed, --seed+1, ...), "
        "all in lockstep so each step is one batched policy call. Prints mean return, success rate and, "
        "where reference scores are known, the D4RL normalised score; writes RUN/eval.json.",
    )
    parser.add_argument("run", type=Path, help="run folder written by `trainer fit`")
    parser.add_argument("--env", help="gymnasium id (default: the environment recorded with the dataset)")
    parser.add_argument("--episodes", type=int, default=20, help="episodes to roll out (default 20)")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed; also seeds the sampler")
    parser.add_argument("--eta-inv", type=float, help="exponential tilt eta^-1 (default: the run's)")
    parser.add_argument("--num-samples", type=int, help="Langevin chains per state (energy models)")
    parser.add_argument("--steps", type=int, help="Langevin steps (energy models)")
    parser.add_argument(
        "--select", choices=("argmin", "softmax"), help="chain selection rule (energy models)"
    )
    parser.add_argument("--out", type=Path, help="report file (default RUN/eval.json)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from trainer.evaluate import evaluate
    from trainer.run import load_policy

    policy = load_policy(args.run)
    report = evaluate(
        policy,
        env_id=args.env,
        episodes=args.episodes,
        seed=args.seed,
        progress=not args.quiet,
        eta_inv=args.eta_inv,
        num_samples=args.num_samples,
        steps=args.steps,
        select=args.select,
    )
    out = args.out or args.run / "eval.json"
    out.write_text(report.to_json() + "\n")
    print(json.dumps(report.summary(), indent=2))
    return 0
