"""`trainer datagen leftmost`: the paper's left-most-goal navigation dataset (section 5.1)."""

from __future__ import annotations

import argparse


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "leftmost",
        help="the left-most-goal navigation task in D dimensions (paper section 5.1)",
        description="Roll out a behaviour policy in irvs/LeftmostGoal-v0 that heads to one of the two goals, "
        "chosen with probability 1/2 per episode; reaching the left-most goal is rewarded, so half the "
        "demonstrations are sub-optimal and the return tells which. --out ending in .hdf5 writes one "
        "D4RL-style file (fast to load) instead of a Minari dataset.",
    )
    parser.add_argument(
        "--out", required=True, help="folder (./path, /path), Minari id (ns/env/name-vN) or file.hdf5"
    )
    parser.add_argument("--dim", type=int, default=2, help="dimension D (the state has 3*D numbers)")
    parser.add_argument(
        "--delta",
        type=float,
        help="discontinuity: goal 2's first coordinate = goal 1's + U(-delta, delta) (default: independent)",
    )
    parser.add_argument(
        "--radius", type=float, default=0.1, help="goals uniform in [-radius, radius]^D (default 0.1)"
    )
    parser.add_argument(
        "--episodes", type=int, default=100_000, help="demonstrations (episodes) to roll out (default 100000)"
    )
    # The old name of --episodes, kept so earlier commands still run.
    parser.add_argument("--size", dest="episodes", type=int, help=argparse.SUPPRESS)
    parser.add_argument(
        "--noise",
        type=float,
        default=None,
        help="relative behaviour noise: each jump misses by about noise x the distance left (default 0.1)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of starts, goals, goal choice and noise")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # The environments (gymnasium, minari) only once the command runs: `trainer --help` builds every parser.
    from trainer.datagen.leftmost import DEFAULT_NOISE, LeftmostSpec, generate_leftmost

    spec = LeftmostSpec(dim=args.dim, delta=args.delta, goal_radius=args.radius)
    noise = DEFAULT_NOISE if args.noise is None else args.noise
    path = generate_leftmost(args.out, spec=spec, size=args.episodes, noise=noise, seed=args.seed)
    print(f"wrote {path}")
    return 0
