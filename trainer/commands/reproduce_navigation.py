"""`trainer reproduce navigation`: the paper's left-most-goal experiments (section 5.1, Figure 4)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from trainer.commands.common import add_list
from trainer.experiments.core import QUICK_HELP


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "navigation",
        help="the left-most-goal navigation task: IRvS vs RvS vs BC on delta, D and epsilon (section 5.1)",
        description="Generate the left-most-goal datasets (100,000 demonstrations each), train IRvS, explicit "
        "RvS (eta_inv = 10) and BC on every setting and seed, choose IRvS's eta_inv on a separate seed and "
        "separate episodes, roll out the test episodes in lockstep, draw the plots and rewrite "
        "docs/results/navigation.md. Finished runs in --work are reused, so an interrupted run resumes.",
    )
    parser.add_argument("--work", type=Path, default=Path("runs/navigation"), help="folder for data and runs")
    parser.add_argument("--docs", type=Path, default=Path("docs/results"), help="where the doc and PNGs go")
    parser.add_argument(
        "--quick",
        action="store_true",
        help=QUICK_HELP
        + " (here: 300 test episodes, 120 selection episodes per eta_inv, delta 1e-1 1e-2 1e-4, D 1 2 4 8)",
    )
    add_list(
        parser,
        "--experiments",
        allowed=("delta", "dim", "radius", "ablation"),
        metavar="NAME",
        help="experiments to run (default delta dim radius; 'ablation' measures each IRvS default on held-out "
        "seeds and selection episodes); the doc keeps the others' latest results",
    )
    add_list(
        parser,
        "--deltas",
        convert=float,
        help="delta values (default 1e-1 1e-2 1e-3 1e-4; --quick: 1e-1 1e-2 1e-4)",
    )
    add_list(parser, "--dims", convert=int, help="dimensions (default 1 2 4 8 16; --quick: 1 2 4 8)")
    add_list(
        parser,
        "--radii",
        convert=float,
        metavar="RADIUS",
        help="test goal radii (default 0.1 0.2 0.4 0.7 1.0)",
    )
    add_list(parser, "--seeds", convert=int, help="training seeds (default 0 1 2; --quick: 0)")
    parser.add_argument("--episodes", type=int, help="test episodes per run (default 1000; --quick: 300)")
    parser.add_argument("--steps", type=int, help="gradient steps of every method (default 3200)")
    parser.add_argument(
        "--jobs", type=int, default=2, help="training processes at a time, one torch thread each (default 2)"
    )
    parser.add_argument(
        "--doc-only",
        action="store_true",
        help="run nothing: rewrite the doc from the results files already in --docs",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # torch (and the environments) only once the command runs: `trainer --help` builds every parser.
    from trainer.experiments.navigation.configuration import NavigationConfig, quick_config
    from trainer.experiments.navigation.pipeline import run_navigation
    from trainer.experiments.navigation.report import write_doc

    config = quick_config() if args.quick else NavigationConfig()
    changes: dict = {}
    if args.experiments:
        changes["experiments"] = tuple(args.experiments)
    for name in ("deltas", "dims", "radii", "seeds"):
        if getattr(args, name):
            changes[name] = tuple(getattr(args, name))
    if args.episodes is not None:
        changes["test_episodes"] = args.episodes
    if args.steps is not None:
        changes["steps"] = args.steps
    changes["jobs"] = args.jobs
    config = dataclasses.replace(config, **changes)
    docs_dir = args.docs / "navigation"
    if args.doc_only:
        print(f"wrote {write_doc(docs_dir, args.docs / 'navigation.md')}")
        return 0
    # --quick results live beside the full protocol's (navigation/quick/), and the doc shows both.
    out_dir = docs_dir / "quick" if args.quick else docs_dir
    run_navigation(args.work, out_dir, config, command=_command(args), progress=not args.quiet)
    doc = write_doc(docs_dir, args.docs / "navigation.md")
    print(f"wrote {doc}")
    return 0


def _command(args: argparse.Namespace) -> str:
    # --work is left out: where the cache lives changes no result, and the page names a command anyone can run.
    parts = ["trainer reproduce navigation"]
    if args.quick:
        parts.append("--quick")
    if args.experiments:
        parts.append("--experiments " + " ".join(args.experiments))
    for name in ("deltas", "dims", "radii", "seeds"):
        if getattr(args, name):
            parts.append(f"--{name} " + " ".join(f"{v:g}" for v in getattr(args, name)))
    for flag, value in (
        ("--episodes", args.episodes),
        ("--steps", args.steps),
    ):
        if value is not None:
            parts.append(f"{flag} {value}")
    return " ".join(parts)
