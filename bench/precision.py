"""Precision benchmark: the service's sampler at fp32 (ONNX Runtime), bf16 (OpenVINO) and int8 (quantised),
side by side in one run on the same file, as actions/s and as ratios to fp32.

    python -m bench.precision --threads 2 --json bench/results/precision.json

The net is the paper's 512x8 energy model (`bench.common.export_bench_model`, random weights: speed does not
depend on them). Each precision runs the full K-step tilted Langevin chain and the selection in a process of its
own, loaded through `service.model.load_model(precision=...)` exactly as `irvs-service --precision` loads it;
they take turns, and the time is the best of the rounds (`bench.sampler.best_times`). The CPU's bf16 flags are
recorded beside the figures: without AMX or AVX512_BF16, or without OpenVINO, bf16 falls back to fp32 and the
table says so.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import cpu_flags, export_bench_model, machine, print_table, write_json
from bench.sampler import OBS_DIM, Contender, best_times
from service.model import load_model
from service.sampler import Sampler

DEFAULT_SIZES = "1x64,16x64,64x64"
PRECISIONS = ("fp32", "bf16", "int8")
# The issue's bar: bf16 at least this many times fp32's actions/s at these sizes.
TARGET_BF16 = {"16x64": 3.0, "64x64": 3.0}


def _precision_worker(conn, model_path: str, precision: str, threads: int, clock: str) -> None:
    """(batch, chains, steps) in, seconds of one full sampler call out: wall time, or the CPU time of every
    thread of this process (`--clock cpu`: what the call cost, whatever else the machine runs)."""
    try:
        model = load_model(model_path, threads=threads, precision=precision)
        conn.send((model.precision, model.engine.runtime if model.engine else "none", model.precision_reason))
        sampler = Sampler(model)
        spec = sampler.default_spec
        now = time.process_time if clock == "cpu" else time.perf_counter
        rng = np.random.default_rng(0)
        while (job := conn.recv()) is not None:
            batch, chains, steps = job
            obs = rng.standard_normal((batch, OBS_DIM)).astype(np.float32)
            start = now()
            sampler.sample(obs, spec.replace(num_samples=chains, steps=steps), seed=0)
            conn.send(now() - start)
    except Exception as exc:  # the parent reports it; a worker must not hang the benchmark
        conn.send(f"{type(exc).__name__}: {exc}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.precision", description=__doc__.split("\n\n")[0])
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--depth", type=int, default=8)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--sizes", default=DEFAULT_SIZES, help="comma-separated BxN (states x chains)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="rounds per size at least")
    parser.add_argument("--min-seconds", type=float, default=2.0, help="more rounds for quick sizes")
    parser.add_argument("--precisions", default=",".join(PRECISIONS))
    parser.add_argument(
        "--clock",
        choices=["wall", "cpu"],
        default="wall",
        help="time a call by the wall clock, or by the CPU time of the process's threads (a shared machine: "
        "with --threads 1 no runtime spins idle threads, so CPU time is the call's own cost)",
    )
    parser.add_argument("--json", type=Path, default=Path("bench/results/precision.json"))
    args = parser.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="irvs-bench-"))
    try:
        model_path = export_bench_model(tmp / "bench.onnx", args.width, args.depth, steps=args.steps)
        precisions = [p.strip() for p in args.precisions.split(",") if p.strip()]
        contenders: dict[str, Contender] = {}
        served: dict[str, dict[str, str]] = {}
        for precision in precisions:
            contender = Contender(_precision_worker, str(model_path), precision, args.threads, args.clock)
            answer = contender.conn.recv()
            if isinstance(answer, str):
                raise RuntimeError(f"{precision}: {answer}")
            got, runtime, reason = answer
            served[precision] = {"served": got, "runtime": runtime, "reason": reason}
            print(f"{precision}: {reason} [{runtime}]")
            contenders[precision] = contender
        rows, results = [], []
        for size in args.sizes.split(","):
            batch, chains = (int(x) for x in size.lower().split("x"))
            best, rounds = best_times(contenders, batch, chains, args.steps, args.repeats, args.min_seconds)
            per_s = {p: batch / best[p] for p in precisions}
            ratio = {p: per_s[p] / per_s["fp32"] for p in precisions} if "fp32" in per_s else {}
            results.append(
                {"size": size, "batch": batch, "chains": chains, "rounds": rounds, "seconds": best,
                 "actions_per_s": per_s, "ratio_to_fp32": ratio}
            )  # fmt: skip
            row = (
                [size, rounds]
                + [per_s[p] for p in precisions]
                + [ratio.get(p, float("nan")) for p in precisions]
            )
            rows.append(row)
        for contender in contenders.values():
            contender.close()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    flags = cpu_flags()
    print(
        f"\n{args.width}x{args.depth} energy net, {args.steps} steps, {args.threads} threads; actions/s = states "
        f"per full sampler call, {args.clock} clock (best of the rounds); CPU flags: {' '.join(flags) or 'none'}"
    )
    headers = ["BxN", "rounds"] + [f"{p} act/s" for p in precisions] + [f"{p}/fp32" for p in precisions]
    print_table(headers, rows)
    bars = {}
    for item in results:
        if item["size"] in TARGET_BF16 and "bf16" in item["ratio_to_fp32"]:
            bars[item["size"]] = {
                "bf16_ratio": item["ratio_to_fp32"]["bf16"],
                "target": TARGET_BF16[item["size"]],
                "met": item["ratio_to_fp32"]["bf16"] >= TARGET_BF16[item["size"]],
            }
    for size, bar in bars.items():
        print(
            f"bf16 at {size}: {bar['bf16_ratio']:.2f}x fp32 (bar {bar['target']}x): {'met' if bar['met'] else 'NOT met'}"
        )
    write_json(
        args.json,
        {
            "benchmark": "precision",
            "machine": {**machine(), "cpu_flags": flags},
            "net": {"width": args.width, "depth": args.depth},
            "steps": args.steps,
            "threads": args.threads,
            "clock": args.clock,
            "load_average": list(os.getloadavg()),
            "served": served,
            "results": results,
            "bars": bars,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
