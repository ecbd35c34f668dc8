"""Where one Langevin step's time goes inside ONNX Runtime: per-operator kernel time of the exported energy graph.

python -m bench.profile --width 512 --depth 8 --batch 16 --chains 64 --threads 1
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import onnxruntime as ort

from bench.common import ACT_DIM, OBS_DIM, export_bench_model, print_table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.profile", description=__doc__.split("\n\n")[0])
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--depth", type=int, default=8)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--chains", type=int, default=64)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        path = export_bench_model(Path(tmp) / "bench.onnx", args.width, args.depth)
        options = ort.SessionOptions()
        options.intra_op_num_threads = args.threads
        options.enable_profiling = True
        options.profile_file_prefix = str(Path(tmp) / "profile")
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        rng = np.random.default_rng(0)
        shape = (args.batch, args.chains)
        feeds = {
            "obs": rng.standard_normal((args.batch, OBS_DIM)).astype(np.float32),
            "action": rng.uniform(-1, 1, (*shape, ACT_DIM)).astype(np.float32),
            "ret": rng.uniform(-1, 1, (*shape, 1)).astype(np.float32),
        }
        warm = 2
        for _ in range(warm):
            session.run(None, feeds)
        start = time.perf_counter()
        for _ in range(args.runs):
            session.run(None, feeds)
        step_ms = (time.perf_counter() - start) / args.runs * 1000
        events = json.loads(Path(session.end_profiling()).read_text())
    per_op: dict[str, float] = defaultdict(float)
    count: dict[str, int] = defaultdict(int)
    for event in events:
        if event.get("cat") == "Node" and event["name"].endswith("_kernel_time"):
            op = event["args"]["op_name"]
            per_op[op] += event["dur"] / 1000 / (warm + args.runs)
            count[op] += 1
    total = sum(per_op.values())
    print(f"{args.width}x{args.depth} energy graph, B x N = {args.batch} x {args.chains}, {args.threads} threads: "
          f"one call (= one Langevin step) {step_ms:.1f} ms")  # fmt: skip
    print_table(
        ["op", "ms per call", "share", "nodes"],
        [[op, ms, f"{ms / total:.1%}", count[op] // (warm + args.runs)]
         for op, ms in sorted(per_op.items(), key=lambda kv: -kv[1])],
    )  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
