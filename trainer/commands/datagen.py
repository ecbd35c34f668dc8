"""`trainer datagen <generator>`: write a Minari dataset from a scripted behaviour policy."""

from __future__ import annotations

import argparse
import importlib

# Generator modules under trainer/commands/, each exposing `add_parser(subparsers)`.
GENERATORS = ("datagen_didactic", "datagen_pointmaze", "datagen_leftmost", "datagen_kitchen")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "datagen",
        help="generate an offline dataset (written as a Minari dataset)",
        description="Generate an offline dataset by rolling out a scripted behaviour policy, and write it as a "
        "Minari dataset: into a folder (--out ./data/x) or into the local Minari store by id "
        "(--out namespace/env/name-v0; the store is $MINARI_DATASETS_PATH, default ~/.minari/datasets).",
    )
    generators = parser.add_subparsers(dest="generator", metavar="GENERATOR", required=True)
    for name in GENERATORS:
        importlib.import_module(f"trainer.commands.{name}").add_parser(generators)
