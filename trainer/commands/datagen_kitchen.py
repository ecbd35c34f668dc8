"""`trainer datagen kitchen`: FrankaKitchen-v1 datasets from a scripted IK controller (D4RL-style split)."""

from __future__ import annotations

import argparse

from trainer.datagen.variants import KITCHEN_NOISE as DEFAULT_NOISE
from trainer.datagen.variants import KITCHEN_VARIANTS as VARIANTS


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "kitchen",
        help="FrankaKitchen-v1 (microwave, kettle, light switch, slide cabinet) from a scripted IK controller",
        description="Script the four D4RL kitchen target tasks with damped-least-squares IK, with Gaussian action "
        "noise. The controller is Markov: each action is a function of the current state and the episode's task "
        "plan. Variants mirror D4RL: every episode works four objects in the complete order (microwave, kettle, "
        "light switch, slide cabinet), some of them replaced by another object (a burner knob turned or the hinge "
        "cabinet opened): complete (none replaced), partial (half the episodes none, the rest one or two), mixed "
        "(one to three: never all four). Episodes run until the env ends them (all four target tasks, or its "
        "280-step limit). Reward: target tasks completed (return 0-4).",
    )
    parser.add_argument("--out", required=True, help="folder (./path, /path) or Minari id (ns/env/name-vN)")
    parser.add_argument(
        "--variant", choices=VARIANTS, default="complete", help="which split (default complete)"
    )
    parser.add_argument("--episodes", type=int, default=100, help="episodes to roll out (default 100)")
    parser.add_argument(
        "--noise",
        type=float,
        default=DEFAULT_NOISE,
        help=f"std of the Gaussian action noise (default {DEFAULT_NOISE})",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the task plans, noise and resets")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # MuJoCo only once the command runs: `trainer --help` builds every parser.
    from trainer.datagen.kitchen import generate_kitchen

    path = generate_kitchen(
        args.out, variant=args.variant, episodes=args.episodes, noise=args.noise, seed=args.seed
    )
    print(f"wrote {path}")
    return 0
