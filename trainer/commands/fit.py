"""`trainer fit`: train one algorithm on one dataset into a run folder."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from trainer.config import ALGORITHMS, TrainConfig, merge, preset


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "fit",
        help="train a policy on an offline dataset",
        description="Train an algorithm on an offline dataset. The run folder receives config.json (the "
        "resolved config), dataset.json, metrics.jsonl (one JSON line every log_every steps) and "
        "checkpoint.pt (networks, optimiser, schedule, step and generator state: --resume continues exactly).",
    )
    parser.add_argument("--algo", choices=ALGORITHMS, required=True, help="algorithm to train")
    parser.add_argument(
        "--dataset",
        required=True,
        help="Minari id in the local store, a Minari dataset folder, or a D4RL-style .hdf5 file",
    )
    parser.add_argument("--out", required=True, type=Path, help="run folder to write")
    parser.add_argument(
        "--config",
        type=Path,
        help="JSON file of config overrides (nested like config.json; unknown keys are refused)",
    )
    parser.add_argument(
        "--preset",
        choices=("cpu", "paper"),
        default="cpu",
        help="base hyper-parameters: 'cpu' (default, sized for a small CPU) or 'paper' (the appendix tables)",
    )
    parser.add_argument("--steps", type=int, help="gradient steps (overrides the config)")
    parser.add_argument("--seed", type=int, help="seed (overrides the config)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def resolve_config(args: argparse.Namespace) -> TrainConfig:
    config = preset(args.preset)
    # `merge` moves the tilt to the algorithm's default (RvS: 10; trainer.config.default_eta_inv).
    config = merge(config, {"algo": args.algo, "dataset": args.dataset})
    if args.config is not None:
        try:
            raw = json.loads(args.config.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"config file {args.config} does not exist") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"config file {args.config} is not valid JSON: {exc}") from None
        config = merge(config, raw)
    cli: dict = {}
    if args.steps is not None:
        cli["optim"] = {"steps": args.steps}
    if args.seed is not None:
        cli["seed"] = args.seed
    cli["algo"], cli["dataset"] = args.algo, args.dataset
    return merge(config, cli)


def run(args: argparse.Namespace) -> int:
    from trainer.fit import fit

    config = resolve_config(args)
    trainer = fit(config, args.out, resume=args.resume, progress=not args.quiet)
    print(f"trained {config.algo} for {trainer.step} steps: {args.out}")
    return 0
