"""IRvS training steps/s at fp32 against bf16 autocast (`trainer fit --precision bf16`), on the cpu preset.

    python -m bench.train_precision --steps 50 --rounds 3 --json bench/results/train-precision.json

A small didactic dataset is generated into a temporary folder; one `trainer.fit.Trainer` per precision trains on
it, the two taking turns for --rounds rounds of --steps steps each (after --warmup steps apiece); the figure is
each one's best round, by the process's CPU time (the machine is shared) and by wall time. On a CPU without bf16
instructions (amx_bf16 or avx512_bf16) there is nothing to compare: it says so and exits 0.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import torch

from bench.common import cpu_flags, machine, print_table, write_json
from trainer.config import merge, preset
from trainer.datagen.didactic import generate_didactic
from trainer.fit import Trainer
from trainer.precision import resolve_precision


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.train_precision", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--steps", type=int, default=50, help="training steps per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", type=Path, default=Path("bench/results/train-precision.json"))
    args = parser.parse_args(argv)

    flags = cpu_flags()
    try:
        resolve_precision("bf16")
    except ValueError as exc:
        print(f"nothing to compare on this machine: {exc} (CPU flags: {' '.join(flags) or 'none'})")
        return 0

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        data = generate_didactic(str(Path(tmp) / "didactic"), episodes=200, seed=0, progress=False)
        config = merge(preset("cpu"), {"algo": "irvs", "dataset": str(data), "threads": args.threads})
        trainers = {p: Trainer(config, Path(tmp) / p, p) for p in ("fp32", "bf16")}
        for trainer in trainers.values():
            for _ in range(args.warmup):
                trainer.train_step()
        best: dict[str, tuple[float, float]] = {}
        load_start = os.getloadavg()
        for _ in range(args.rounds):
            for name, trainer in trainers.items():
                cpu, wall = time.process_time(), time.perf_counter()
                for _ in range(args.steps):
                    trainer.train_step()
                cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
                old = best.get(name, (float("inf"), float("inf")))
                best[name] = (min(old[0], cpu), min(old[1], wall))
        load_end = os.getloadavg()
    rates = {
        name: {"steps_per_cpu_s": args.steps / c, "steps_per_s": args.steps / w}
        for name, (c, w) in best.items()
    }
    ratio = rates["bf16"]["steps_per_cpu_s"] / rates["fp32"]["steps_per_cpu_s"]
    print(
        f"cpu preset, {args.threads} thread(s), best of {args.rounds} x {args.steps} steps; CPU flags: {' '.join(flags)}"
    )
    print_table(
        ["precision", "steps/CPU-s", "steps/s (wall)"],
        [[name, r["steps_per_cpu_s"], r["steps_per_s"]] for name, r in rates.items()],
    )
    print(f"bf16 / fp32 by CPU time: {ratio:.2f}x")
    write_json(
        args.json,
        {
            "benchmark": "train_precision",
            "machine": {**machine(), "cpu_flags": flags, "load_start": load_start, "load_end": load_end},
            "steps": args.steps,
            "rounds": args.rounds,
            "threads": args.threads,
            "rates": rates,
            "bf16_over_fp32_cpu": ratio,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
