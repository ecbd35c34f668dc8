"""Tiles against one call: the service sampler on the same model and the same session, with its large blocks cut
into row tiles and run as one ONNX Runtime call (`Sampler(..., min_tiled_rows=None)`), taking turns.

    python -m bench.tiles --threads 2 --json bench/results/tiles-threads2.json
    python -m bench.tiles --threads 2 --sizes 1x64,1x256,4x64 --min-rows 64 --json /tmp/small.json  # the threshold
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import OBS_DIM, export_bench_model, machine, print_table, write_json
from service.model import load_model
from service.sampler import MIN_TILED_ROWS, Sampler


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.tiles", description=__doc__.split("\n\n")[0])
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--depth", type=int, default=8)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument(
        "--sizes", default="1x64,4x64,16x64,64x64", help="comma-separated BxN (states x chains)"
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument(
        "--min-rows", type=int, help="tile blocks of at least this many chain rows (default: the service's)"
    )
    parser.add_argument("--json", type=Path, default=Path("bench/results/tiles.json"))
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        model = load_model(
            export_bench_model(Path(tmp) / "bench.onnx", args.width, args.depth), threads=args.threads
        )
    min_rows = args.min_rows if args.min_rows is not None else MIN_TILED_ROWS
    samplers = {
        "tiles": Sampler(model, min_tiled_rows=min_rows),
        "one call": Sampler(model, min_tiled_rows=None),
    }
    flops_chain_step = samplers["tiles"].flops_per_chain_step()
    assert flops_chain_step is not None
    rng = np.random.default_rng(0)
    results, rows = [], []
    for size in args.sizes.split(","):
        batch, chains = (int(x) for x in size.lower().split("x"))
        obs = rng.standard_normal((batch, OBS_DIM)).astype(np.float32)
        spec = samplers["tiles"].default_spec.replace(steps=args.steps, num_samples=chains)
        best = dict.fromkeys(samplers, float("inf"))
        for sampler in samplers.values():
            sampler.sample(obs, spec.replace(steps=2), seed=0)  # warm-up: buffers and kernels
        for _ in range(args.rounds):
            for name, sampler in samplers.items():
                start = time.perf_counter()
                sampler.sample(obs, spec, seed=0)
                best[name] = min(best[name], time.perf_counter() - start)
        flops = flops_chain_step * batch * chains * (args.steps + 1)
        gflops = {name: flops / t / 1e9 for name, t in best.items()}
        tiled = batch * chains >= min_rows
        results.append({"size": size, "tiled": tiled, "seconds": best, "gflops": gflops,
                        "speedup": best["one call"] / best["tiles"]})  # fmt: skip
        rows.append([size, "yes" if tiled else "no (below the threshold)", gflops["one call"], gflops["tiles"],
                     f"{best['one call'] / best['tiles']:.2f}x"])  # fmt: skip
    print(
        f"\n{args.width}x{args.depth} energy net, {args.steps} steps, {args.threads} threads, best of {args.rounds}"
    )
    print_table(["BxN", "tiled", "one call GFLOP/s", "tiles GFLOP/s", "tiles / one call"], rows)
    write_json(
        args.json,
        {
            "benchmark": "tiles",
            "command": "python -m bench.tiles "
            + " ".join(argv if argv is not None else __import__("sys").argv[1:]),
            "net": {"width": args.width, "depth": args.depth, "steps": args.steps},
            "threads": args.threads,
            "min_tiled_rows": min_rows,
            "machine": machine() | {"load_avg": __import__("os").getloadavg()},
            "results": results,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
