"""`trainer datagen didactic`: the paper's four-goal room dataset."""

from __future__ import annotations

import argparse


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "didactic",
        help="the four-goal room of the paper's didactic example",
        description="Roll out a behaviour policy in irvs/FourGoalRoom-v0 that heads to one of the four corner "
        "goals (rewards 1, 0.5, -0.25, -1), chosen uniformly per episode, with Gaussian action noise.",
    )
    parser.add_argument("--out", required=True, help="folder (./path, /path) or Minari id (ns/env/name-vN)")
    parser.add_argument("--episodes", type=int, default=2000, help="episodes to roll out (default 2000)")
    parser.add_argument(
        "--noise", type=float, default=0.3, help="std of the Gaussian action noise (default 0.3)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the goal choice, noise and resets")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # The environments (gymnasium, minari) only once the command runs: `trainer --help` builds every parser.
    from trainer.datagen.didactic import generate_didactic

    path = generate_didactic(args.out, episodes=args.episodes, noise=args.noise, seed=args.seed)
    print(f"wrote {path}")
    return 0
