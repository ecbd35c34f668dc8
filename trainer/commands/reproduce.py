"""`trainer reproduce <experiment>`: regenerate one of the paper's experiments and its doc under docs/results/."""

from __future__ import annotations

import argparse
import importlib

# Experiment command modules under trainer/commands/, each exposing `add_parser(subparsers)`.
EXPERIMENTS = ("reproduce_didactic", "reproduce_navigation", "reproduce_robotic", "reproduce_kitchen_model")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "reproduce",
        help="regenerate one of the paper's experiments (tables, plots and its doc)",
        description="Regenerate one of the paper's experiments end to end (data, training, evaluation, plots) "
        "and rewrite its doc under docs/results/.",
    )
    experiments = parser.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    for name in EXPERIMENTS:
        importlib.import_module(f"trainer.commands.{name}").add_parser(experiments)
