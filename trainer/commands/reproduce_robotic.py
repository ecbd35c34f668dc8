"""`trainer reproduce robotic`: PointMaze and FrankaKitchen datasets made here; IRvS, IBC, BC and RvS on each."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "robotic",
        help="PointMaze and FrankaKitchen: controller check, datasets, IRvS/IBC/BC/RvS (docs/results/robotic.md)",
        description="Check the scripted kitchen controller over 50 noise-free seeded episodes, generate the "
        "PointMaze and kitchen datasets, train IRvS, IBC, BC and RvS (eta_inv = 10) on each for 3 seeds, "
        "evaluate 20 episodes per run, and rewrite docs/results/robotic.md with the config and CPU time of "
        "each run. Sized for a 2-core CPU; see the doc for the time it took.",
    )
    parser.add_argument("--work", type=Path, default=Path("runs/robotic"), help="folder for data and runs")
    parser.add_argument("--docs", type=Path, default=Path("docs/results"), help="where robotic.md goes")
    parser.add_argument("--steps", type=int, help="gradient steps per run (default 1000)")
    parser.add_argument("--seeds", type=int, default=3, help="training seeds per cell (default 3)")
    parser.add_argument("--episodes", type=int, default=20, help="evaluation episodes per run (default 20)")
    parser.add_argument("--datasets", help="comma-separated subset of the dataset names (default: all four)")
    parser.add_argument("--algos", help="comma-separated subset of irvs,ibc,bc,rvs (default: all)")
    parser.add_argument(
        "--controller-only",
        action="store_true",
        help="only the 50-episode noise-free kitchen controller check (about 2 CPU minutes)",
    )
    parser.add_argument("--skip-controller", action="store_true", help="skip the controller check")
    parser.add_argument(
        "--doc-only",
        action="store_true",
        help="rewrite the doc from WORK/results.json of an earlier run (no data, training or rollouts)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from trainer.experiments.robotic import RoboticConfig, check_kitchen_controller, run_robotic, write_doc

    config = RoboticConfig(seeds=tuple(range(args.seeds)), eval_episodes=args.episodes)
    if args.controller_only:
        print(
            json.dumps(
                check_kitchen_controller(config.controller_episodes, progress=not args.quiet), indent=2
            )
        )
        return 0
    if args.doc_only:
        results_file = args.work / "results.json"
        if not results_file.is_file():
            raise FileNotFoundError(f"{results_file} does not exist; run `trainer reproduce robotic` first")
        results = json.loads(results_file.read_text())
        doc = write_doc(results, args.docs / "robotic.md", command=results.get("command", _command(args)))
        print(f"wrote {doc}")
        return 0
    if args.steps is not None:
        config.train.optim.steps = args.steps
    if args.datasets:
        wanted = args.datasets.split(",")
        unknown = sorted(set(wanted) - {d.name for d in config.datasets})
        if unknown:
            raise ValueError(
                f"unknown dataset(s) {', '.join(unknown)}; choose from {', '.join(d.name for d in config.datasets)}"
            )
        config.datasets = [d for d in config.datasets if d.name in wanted]
    if args.algos:
        config.algos = tuple(args.algos.split(","))
    results = run_robotic(
        args.work,
        config,
        progress=not args.quiet,
        skip_controller=args.skip_controller,
        command=_command(args),
    )
    doc = write_doc(results, args.docs / "robotic.md", command=_command(args))
    print(f"wrote {doc}")
    return 0


def _command(args: argparse.Namespace) -> str:
    parts = ["trainer reproduce robotic"]
    if args.steps is not None:
        parts.append(f"--steps {args.steps}")
    if args.seeds != 3:
        parts.append(f"--seeds {args.seeds}")
    if args.episodes != 20:
        parts.append(f"--episodes {args.episodes}")
    if args.datasets:
        parts.append(f"--datasets {args.datasets}")
    if args.algos:
        parts.append(f"--algos {args.algos}")
    if args.skip_controller:
        parts.append("--skip-controller")
    return " ".join(parts)
