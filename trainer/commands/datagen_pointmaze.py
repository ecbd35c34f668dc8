"""`trainer datagen pointmaze`: PointMaze datasets of mixed expertise (planner + PD controller)."""

from __future__ import annotations

import argparse

from trainer.datagen.variants import MAZES
from trainer.datagen.variants import POINTMAZE_VARIANTS as VARIANTS


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "pointmaze",
        help="PointMaze (UMaze, Medium) from a BFS waypoint planner and a PD controller",
        description="Roll out a BFS waypoint planner over the maze cells with a PD controller "
        "(a = 10 (waypoint - position) - velocity), Gaussian action noise, clipped to the box. Variants: "
        "expert (noise 0.1), noisy (0.5), mixed (a third each of expert, noisy and goal-agnostic wandering). "
        "Records the random-policy and noise-free-planner mean returns as reference min/max scores.",
    )
    parser.add_argument("--out", required=True, help="folder (./path, /path) or Minari id (ns/env/name-vN)")
    parser.add_argument("--maze", choices=tuple(MAZES), default="umaze", help="maze layout (default umaze)")
    parser.add_argument("--variant", choices=VARIANTS, default="mixed", help="behaviour mix (default mixed)")
    parser.add_argument("--episodes", type=int, default=300, help="episodes to roll out (default 300)")
    parser.add_argument(
        "--ref-episodes", type=int, default=20, help="episodes of each reference policy (default 20)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the behaviour mix, noise and resets")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # MuJoCo only once the command runs: `trainer --help` builds every parser.
    from trainer.datagen.pointmaze import generate_pointmaze

    path = generate_pointmaze(
        args.out,
        maze=args.maze,
        variant=args.variant,
        episodes=args.episodes,
        seed=args.seed,
        ref_episodes=args.ref_episodes,
    )
    print(f"wrote {path}")
    return 0
