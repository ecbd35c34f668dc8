"""Training-step speed of the cpu preset on one torch thread: CPU seconds per step and steps/s.

Runs `trainer fit`'s own step (Trainer.train_step) for IRvS (128x2 residual energy net, batch 128, 8
counter-examples from 10-step Langevin chains) and the explicit RvS and BC beside it, on a left-most-goal dataset
generated in a temporary folder. The algorithms take turns, `--repeats` rounds of `--steps` steps each after a
warm-up, so a drifting machine slows them alike. CPU seconds (time.process_time) are the figure to compare on a
shared machine; steps/s is wall-clock and says how loaded the machine was. The JSON records the load average
and the CPU flags.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.common import cpu_flags, machine, print_table, write_json
from trainer.config import merge, preset
from trainer.datagen.leftmost import LeftmostSpec, generate_leftmost
from trainer.fit import Trainer

ALGOS = ("irvs", "rvs", "bc")


def _vector_flags() -> list[str]:
    """The SIMD flags the fp32 kernels run on (bench.common.cpu_flags lists the reduced-precision ones)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                return [f for f in ("avx", "avx2", "fma", "avx512f") if f in have]
    except OSError:
        pass
    return []


def build_trainers(algos: list[str], dataset: str, work: Path) -> dict[str, Any]:
    trainers = {}
    for algo in algos:
        config = merge(preset("cpu"), {"algo": algo, "dataset": dataset, "threads": 1, "device": "cpu"})
        trainers[algo] = Trainer(config, work / algo)
    return trainers


def measure(trainers: dict[str, Any], steps: int, warmup: int, repeats: int) -> list[dict[str, Any]]:
    for trainer in trainers.values():
        for _ in range(warmup):
            trainer.train_step()
    cpu: dict[str, list[float]] = {algo: [] for algo in trainers}
    wall: dict[str, list[float]] = {algo: [] for algo in trainers}
    for _ in range(repeats):
        for algo, trainer in trainers.items():  # the algorithms take turns within each round
            cpu_start, wall_start = time.process_time(), time.perf_counter()
            for _ in range(steps):
                trainer.train_step()
            cpu[algo].append((time.process_time() - cpu_start) / steps)
            wall[algo].append((time.perf_counter() - wall_start) / steps)
    return [
        {
            "algo": algo,
            "steps": steps,
            "repeats": repeats,
            "cpu_s_per_step": statistics.median(cpu[algo]),
            "cpu_s_per_step_all": cpu[algo],
            "steps_per_s": 1.0 / statistics.median(wall[algo]),
            "steps_per_s_all": [1.0 / w for w in wall[algo]],
        }
        for algo in trainers
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.fit_speed", description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=100, help="steps per timed round (default 100)")
    parser.add_argument("--warmup", type=int, default=10, help="untimed steps first (default 10)")
    parser.add_argument("--repeats", type=int, default=3, help="timed rounds per algorithm (default 3)")
    parser.add_argument(
        "--algos", default=",".join(ALGOS), help=f"comma-separated (default {','.join(ALGOS)})"
    )
    parser.add_argument("--episodes", type=int, default=2000, help="left-most-goal episodes to train on")
    parser.add_argument("--json", type=Path, default=Path("bench/results/fit_speed.json"))
    args = parser.parse_args(argv)
    algos = [a for a in args.algos.split(",") if a]
    unknown = sorted(set(algos) - set(ALGOS))
    if unknown or args.steps < 1 or args.repeats < 1 or args.warmup < 0 or args.episodes < 1:
        parser.error(
            f"--algos from {', '.join(ALGOS)} (got {unknown or algos}); --steps, --repeats, --episodes >= 1"
        )

    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="fit-speed-") as tmp:
        work = Path(tmp)
        dataset = str(
            generate_leftmost(
                str(work / "leftmost.hdf5"), spec=LeftmostSpec(dim=2), size=args.episodes, seed=1
            )
        )
        results = measure(build_trainers(algos, dataset, work), args.steps, args.warmup, args.repeats)
    load_after = os.getloadavg()

    print_table(
        ["algo", "CPU ms/step", "CPU ms/step (each round)", "steps/s (wall)"],
        [
            [
                r["algo"],
                1e3 * r["cpu_s_per_step"],
                " ".join(f"{1e3 * c:.1f}" for c in r["cpu_s_per_step_all"]),
                r["steps_per_s"],
            ]
            for r in results
        ],
    )
    print(
        f"load average {load_before[0]:.1f} before, {load_after[0]:.1f} after; flags {' '.join(_vector_flags())}"
    )
    write_json(
        args.json,
        {
            "command": "python -m bench.fit_speed " + " ".join(sys.argv[1:] if argv is None else argv),
            "preset": "cpu",
            "threads": 1,
            "episodes": args.episodes,
            "results": results,
            "load_average": {"before": load_before, "after": load_after},
            "machine": {**machine(), "cpu_flags": cpu_flags(), "vector_flags": _vector_flags()},
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
