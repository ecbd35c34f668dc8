"""`trainer reproduce didactic`: the paper's Figure 2 (four-goal room, eta_inv = 0 and 5)."""

from __future__ import annotations

import argparse
from pathlib import Path

from trainer.config import _deep_update, read_config_file
from trainer.experiments.core import QUICK_HELP, results_dir
from trainer.experiments.didactic.configuration import QUICK_ROLLOUTS, DidacticConfig


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "didactic",
        help="the four-goal room of the paper's section 3.2 (Figure 2)",
        description="Generate the four-goal dataset, train IRvS with the cpu preset (a cached run: a rerun with "
        "the same settings reuses it), roll out episodes from the start region for eta_inv = 0 (`sample` "
        "selection, a draw from p(a, G | s), and `softmax` beside it) and eta_inv = 5 (argmin), draw the Figure 2 panels and the "
        "diagnostics, and rewrite docs/results/didactic.md.",
    )
    parser.add_argument(
        "--work", type=Path, default=Path("runs/didactic"), help="folder for data and the cached run"
    )
    parser.add_argument("--docs", type=Path, default=Path("docs/results"), help="where the doc and PNGs go")
    parser.add_argument("--seed", type=int, default=0, help="seed of data, training and rollouts")
    parser.add_argument("--steps", type=int, help="gradient steps (default: the cpu preset's)")
    parser.add_argument("--rollouts", type=int, default=200, help="rollouts per setting (default 200)")
    parser.add_argument(
        "--config",
        type=Path,
        help="JSON file of training-config overrides on the cpu preset (nested like config.json), for variants",
    )
    parser.add_argument("--quick", action="store_true", help=QUICK_HELP)
    parser.add_argument(
        "--doc-only",
        action="store_true",
        help="run nothing: rewrite the doc from the results files in --docs",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # torch (and the environments) only once the command runs: `trainer --help` builds every parser.
    from trainer.experiments.didactic.protocol import run_didactic
    from trainer.experiments.didactic.report import write_doc

    docs_dir = args.docs / "didactic"
    if not args.doc_only:
        config = DidacticConfig(
            seed=args.seed,
            rollouts=QUICK_ROLLOUTS if args.quick else args.rollouts,
            train_overrides=_overrides(args),
        )
        run_didactic(
            args.work,
            results_dir(docs_dir, args.quick),
            config,
            progress=not args.quiet,
            command=_command(args),
        )
    print(f"wrote {write_doc(docs_dir, args.docs / 'didactic.md')}")
    return 0


def _overrides(args: argparse.Namespace) -> dict:
    overrides: dict = {}
    if args.config is not None:
        overrides = read_config_file(args.config)
    if args.steps is not None:
        _deep_update(overrides, {"optim": {"steps": args.steps}})
    return overrides


def _command(args: argparse.Namespace) -> str:
    parts = ["trainer reproduce didactic"]
    if args.quick:
        parts.append("--quick")
    if args.seed:
        parts.append(f"--seed {args.seed}")
    if args.steps is not None:
        parts.append(f"--steps {args.steps}")
    if args.config is not None:
        parts.append(f"--config {args.config}")
    if args.rollouts != 200 and not args.quick:
        parts.append(f"--rollouts {args.rollouts}")
    return " ".join(parts)
