"""`trainer reproduce didactic`: the paper's Figure 2 (four-goal room, eta_inv = 0 and 5)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "didactic",
        help="the four-goal room of the paper's section 3.2 (Figure 2)",
        description="Generate the four-goal dataset, train IRvS, roll out 200 episodes from the start region "
        "for eta_inv = 0 (softmax selection: a draw from p(a, G | s)) and eta_inv = 5 (argmin), draw the "
        "Figure 2 panels and rewrite docs/results/didactic.md. About 10 minutes on 2 CPU cores.",
    )
    parser.add_argument(
        "--work", type=Path, default=Path("runs/didactic"), help="folder for data and the run"
    )
    parser.add_argument("--docs", type=Path, default=Path("docs/results"), help="where the doc and PNGs go")
    parser.add_argument("--seed", type=int, default=0, help="seed of data, training and rollouts")
    parser.add_argument("--steps", type=int, help="gradient steps (default: the experiment's 2000)")
    parser.add_argument("--rollouts", type=int, default=200, help="rollouts per setting (default 200)")
    parser.add_argument("--width", type=int, help="energy-net width (default: the experiment's 128)")
    parser.add_argument("--depth", type=int, help="energy-net depth, even (default: the experiment's)")
    parser.add_argument("--quick", action="store_true", help="a 2-minute smoke run: 300 steps, 50 rollouts")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from trainer.experiments.didactic import DidacticConfig, run_didactic, write_doc

    config = DidacticConfig(seed=args.seed, rollouts=50 if args.quick else args.rollouts)
    if args.width is not None:
        config.train.network.width = args.width
    if args.depth is not None:
        config.train.network.depth = args.depth
    if args.steps is not None:
        config.train.optim.steps = args.steps
    elif args.quick:
        config.train.optim.steps = 300
    results = run_didactic(args.work, args.docs / "didactic", config, progress=not args.quiet)
    doc = write_doc(results, args.docs / "didactic.md", command=_command(args))
    print(f"wrote {doc}")
    return 0


def _command(args: argparse.Namespace) -> str:
    parts = ["trainer reproduce didactic"]
    if args.quick:
        parts.append("--quick")
    if args.seed:
        parts.append(f"--seed {args.seed}")
    for flag in ("steps", "width", "depth"):
        if getattr(args, flag) is not None:
            parts.append(f"--{flag} {getattr(args, flag)}")
    if args.rollouts != 200 and not args.quick:
        parts.append(f"--rollouts {args.rollouts}")
    return " ".join(parts)
