"""`trainer reproduce robotic`: PointMaze and FrankaKitchen datasets made here; IRvS, IBC, BC, RvS and d3rlpy's
IQL, TD3+BC and CQL at one CPU budget, selected on separate seeds and episodes."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from trainer.commands.common import add_list
from trainer.experiments.robotic.ablation_rows import ABLATION_SETS
from trainer.experiments.robotic.configuration import (
    ABLATION_FILE,
    D3RLPY_ALGOS,
    PROJECT_ALGOS,
    RoboticConfig,
)

# The methods --algos may name (the configuration imports no torch, so the command line is checked without it).
METHODS = PROJECT_ALGOS + D3RLPY_ALGOS


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "robotic",
        help="PointMaze and FrankaKitchen: every method at one CPU budget (docs/results/robotic.md)",
        description="Check the scripted kitchen controller, generate the PointMaze and kitchen datasets, train "
        "IRvS, IBC, BC, RvS and (with the 'baselines' extra) d3rlpy's IQL, TD3+BC and CQL for the same CPU seconds "
        "each, pick eta_inv on a separate seed and separate episodes, test 3 seeds x 50 episodes, and write "
        "docs/results/robotic.md, docs/results/robotic/results.json and one learning-curve PNG per dataset. "
        "Fits and evaluations are cached under --work: a stopped run resumes, --doc-only retrains nothing.",
    )
    parser.add_argument(
        "--work", type=Path, default=Path("runs/robotic"), help="cache of data, runs and evals"
    )
    parser.add_argument("--docs", type=Path, default=Path("docs/results"), help="where robotic.md goes")
    parser.add_argument("--cpu-seconds", type=float, help="training CPU seconds per run (default 120)")
    add_list(
        parser,
        "--seeds",
        convert=int,
        default=(0, 1, 2),
        help="tested training seeds of every cell (default 0 1 2)",
    )
    parser.add_argument(
        "--episodes", type=int, default=50, help="test episodes per training seed (default 50)"
    )
    parser.add_argument(
        "--selection-episodes", type=int, help="selection episodes per candidate (default 20)"
    )
    add_list(
        parser,
        "--curve-fractions",
        convert=float,
        metavar="FRACTION",
        help="fractions of the budget for the curve (default 0.25 0.5)",
    )
    add_list(parser, "--datasets", metavar="NAME", help="subset of the dataset names (default: all)")
    add_list(
        parser,
        "--algos",
        allowed=METHODS,
        metavar="ALGO",
        help=f"subset of the methods (default: all of {' '.join(METHODS)})",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=len(os.sched_getaffinity(0)),
        help="tasks at once, one process each (default: one per CPU core this process may use, "
        f"{len(os.sched_getaffinity(0))} here); every run's budget is CPU seconds on one thread, so this changes "
        "the wall time only",
    )
    parser.add_argument(
        "--reduced",
        help="a sentence the page prints to say how this run is smaller than the full protocol",
    )
    parser.add_argument(
        "--export-kitchen",
        type=Path,
        metavar="ONNX",
        help="also export the kitchen IRvS run chosen on selection episodes (e.g. models/kitchen.onnx)",
    )
    parser.add_argument(
        "--cached-only",
        action="store_true",
        help="train and roll out nothing: report the cells already cached under --work and list the missing ones",
    )
    parser.add_argument("--controller-only", action="store_true", help="only the kitchen controller check")
    parser.add_argument("--skip-controller", action="store_true", help="skip the controller check")
    parser.add_argument(
        "--doc-only",
        action="store_true",
        help="rewrite the page from docs/results/robotic/results.json (no data, training or rollouts)",
    )
    parser.add_argument(
        "--ablation",
        action="store_true",
        help="instead of the comparison: IRvS with one setting changed per row, trained on the selection seed "
        "for the budget and scored on the selection episodes (--datasets default: pointmaze-umaze-mixed); "
        "writes docs/results/robotic/ablation.json and the page's ablation section",
    )
    parser.add_argument(
        "--ablation-set",
        default="shared",
        choices=tuple(ABLATION_SETS),
        help="with --ablation: which set of rows (trainer/experiments/robotic/ablation_rows.py): "
        "'shared' (default: one change to the settings every method shares, on the selection seed), "
        "'pointmaze-medium' (IRvS's protocol settings on pointmaze-medium-mixed, six selection-only seeds, with "
        "path plots; writes docs/results/robotic/ablation-pointmaze-medium.json and its PNGs) or 'activation' "
        "(the protocol's IRvS with a ReLU and a SiLU energy net on every dataset; writes "
        "docs/results/robotic/ablation-activation.json)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # torch and MuJoCo only once the command runs (here and below): `trainer --help` builds every parser.
    from trainer.experiments.robotic.data import check_kitchen_controller
    from trainer.experiments.robotic.graph import run_robotic
    from trainer.experiments.robotic.report import write_doc, write_results_json

    page = args.docs / "robotic.md"
    folder = args.docs / "robotic"
    if args.doc_only:
        results_file = folder / "results.json"
        if not results_file.is_file():
            raise FileNotFoundError(f"{results_file} does not exist; run `trainer reproduce robotic` first")
        results = json.loads(results_file.read_text())
        written = write_doc(results, page, command=results["command"], ablation=_ablation(folder))
        print(f"wrote {written}")
        _export(results, args.export_kitchen, args.work)
        return 0
    config = RoboticConfig(seeds=tuple(args.seeds), test_episodes=args.episodes)
    if args.controller_only:
        print(
            json.dumps(
                check_kitchen_controller(config.controller_episodes, progress=not args.quiet), indent=2
            )
        )
        return 0
    if args.cpu_seconds is not None:
        if args.cpu_seconds <= 0:
            raise ValueError(f"--cpu-seconds must be > 0, got {args.cpu_seconds}")
        config.cpu_seconds = args.cpu_seconds
    if args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    config.jobs = args.jobs
    config.cached_only = args.cached_only
    if args.selection_episodes is not None:
        config.selection_episodes = args.selection_episodes
    if args.curve_fractions:
        fractions = tuple(args.curve_fractions)
        if not all(0 < f < 1 for f in fractions):
            raise ValueError(
                f"--curve-fractions must lie strictly between 0 and 1, got {' '.join(map(str, fractions))}"
            )
        config.curve_fractions = fractions
    if args.ablation and not args.datasets:
        args.datasets = list(ABLATION_SETS[args.ablation_set].datasets)
    if args.datasets:
        wanted = list(args.datasets)
        unknown = sorted(set(wanted) - {d.name for d in config.datasets})
        if unknown:
            raise ValueError(
                f"unknown dataset(s) {', '.join(unknown)}; choose from {', '.join(d.name for d in config.datasets)}"
            )
        config.datasets = [d for d in config.datasets if d.name in wanted]
    if args.algos:
        algos = tuple(args.algos)
        unknown = sorted(set(algos) - set(config.algos))
        if unknown:
            raise ValueError(f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(config.algos)}")
        config.algos = algos
    command = _command(args)
    if args.ablation:
        return _run_ablation(args, config, command, page, folder)

    def write(results: dict) -> None:
        results["config"]["reduced"] = args.reduced
        write_results_json(results, folder)
        write_doc(results, page, command=command, ablation=_ablation(folder))

    results = run_robotic(
        args.work,
        config,
        progress=not args.quiet,
        skip_controller=args.skip_controller,
        command=command,
        on_dataset=write,
    )
    write(results)
    print(f"wrote {page} and {folder / 'results.json'}")
    _export(results, args.export_kitchen, args.work)
    return 0


def _ablation(folder: Path) -> dict | None:
    file = folder / ABLATION_FILE
    return json.loads(file.read_text()) if file.is_file() else None


def _run_ablation(args: argparse.Namespace, config, command: str, page: Path, folder: Path) -> int:
    """The ablation set on the chosen datasets; its JSON after every cell, then its path plots (a set that keeps
    paths) and the page (the shared set, when the comparison's results are there to render it from)."""
    # torch and MuJoCo: as in run.
    from trainer.experiments.robotic.ablation import ablation_section, plot_set_paths, run_ablation
    from trainer.experiments.robotic.data import generate
    from trainer.experiments.robotic.report import write_doc

    chosen = ABLATION_SETS[args.ablation_set]
    datasets = [
        (spec, generate(spec, args.work / "data", progress=not args.quiet, cached_only=config.cached_only)[0])
        for spec in config.datasets
    ]
    folder.mkdir(parents=True, exist_ok=True)
    out = folder / chosen.file

    def write(ablation: dict) -> None:
        out.write_text(json.dumps(ablation, indent=1) + "\n")

    ablation = run_ablation(config, datasets, args.work, ablation=chosen, command=command, on_row=write)
    write(ablation)
    if chosen.paths:
        for written in plot_set_paths(config, datasets, args.work, chosen, folder):
            print(f"wrote {written}")
    if chosen.file != ABLATION_FILE:
        print("\n".join(ablation_section(ablation, config.cpu_seconds)))
        print(f"wrote {out}")
        return 0
    results_file = folder / "results.json"
    if results_file.is_file():
        results = json.loads(results_file.read_text())
        write_doc(results, page, command=results["command"], ablation=ablation)
        print(f"wrote {page} and {folder / ABLATION_FILE}")
    else:
        print(f"wrote {folder / ABLATION_FILE} (no results.json to render {page} from yet)")
    return 0


def _export(results: dict, out: Path | None, work: Path) -> None:
    # torch: as in run.
    from trainer.experiments.robotic.protocol import export_kitchen

    if out is None:
        return
    written = export_kitchen(results, out, work)
    print(f"wrote {written}" if written else "no kitchen IRvS run to export")


def _command(args: argparse.Namespace) -> str:
    parts = ["trainer reproduce robotic"]
    if args.cpu_seconds is not None:
        parts.append(f"--cpu-seconds {args.cpu_seconds:g}")
    if tuple(args.seeds) != (0, 1, 2):
        parts.append("--seeds " + " ".join(map(str, args.seeds)))
    if args.episodes != 50:
        parts.append(f"--episodes {args.episodes}")
    if args.selection_episodes is not None:
        parts.append(f"--selection-episodes {args.selection_episodes}")
    if args.curve_fractions:
        parts.append("--curve-fractions " + " ".join(f"{f:g}" for f in args.curve_fractions))
    if args.datasets:
        parts.append("--datasets " + " ".join(args.datasets))
    if args.algos:
        parts.append("--algos " + " ".join(args.algos))
    if args.skip_controller:
        parts.append("--skip-controller")
    if args.ablation:
        parts.append("--ablation")
        if args.ablation_set != "shared":
            parts.append(f"--ablation-set {args.ablation_set}")
    return " ".join(parts)
