"""HTTP and Zenoh benchmark: two `irvs-service` processes, dynamic batching on (--max-batch 64 --max-delay-ms 2)
and off (--max-batch 1), get one-row /act requests at concurrency 1, 8 and 64, taking turns for --rounds rounds
(each keeps its best); then Zenoh query round trips against the batching-on server. The in-process sampler time
of one request, and of one row inside a 64-row call (what merging can gain at most), are measured beside it.

    python -m bench.http --json bench/results/http.json

The default model is the `cpu` preset's size (256x2 energy net, 50 steps, 32 chains), untrained: speed does not
depend on the weights. Clients run in this process (keep-alive HTTP/1.1 connections on one asyncio loop; threads for
Zenoh queries), on the same machine as the server, so they share its cores.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import zenoh

from bench.common import (
    ServiceProcess,
    export_bench_model,
    free_port,
    machine,
    print_table,
    read_http_response,
    write_json,
)
from service.model import load_model
from service.protocol.keys import ZenohKeys
from service.protocol.zenoh_config import zenoh_config
from service.sampler import Sampler

ROOT = Path(__file__).resolve().parents[1]


def median_ms(call, repeats: int) -> float:
    """Median wall time of `call(i)` for i in range(repeats), in ms, after one warm-up call."""
    call(0)
    times = []
    for i in range(repeats):
        start = time.perf_counter()
        call(i)
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1000)


def in_process_reference(model: Path, threads: int, body: dict) -> tuple[float, float]:
    """One request's sampler time (same threads, same settings), and the per-row time inside a 64-row call:
    their ratio is what merging can gain at most (the batching ceiling)."""
    sampler = Sampler(load_model(model, threads=threads))
    obs = np.asarray(body["observations"], dtype=np.float32)
    merged = np.repeat(obs, 64, axis=0)
    one = median_ms(lambda i: sampler.sample(obs, seed=i), 50)
    return one, median_ms(lambda i: sampler.sample(merged, seed=i), 3) / 64


def summarise(
    latencies: list[float], elapsed: float, sampler_ms: list[float], batch_rows: list[int]
) -> dict[str, float]:
    lat = np.asarray(latencies) * 1000
    # The server reports the sampler call that served each request: latency minus that is the transport,
    # parsing and queueing overhead of the very same request (robust to load drifting during the run).
    overhead = lat - np.asarray(sampler_ms)
    return {
        "requests": len(lat),
        "requests_per_s": len(lat) / elapsed,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "sampler_p50_ms": float(np.percentile(sampler_ms, 50)),
        "overhead_p50_ms": float(np.percentile(overhead, 50)),
        # Rows in the sampler call that served each request: how much merging happened.
        "batch_rows_p50": float(np.percentile(batch_rows, 50)),
    }


def http_load(url: str, body: dict, concurrency: int, total: int) -> dict[str, float]:
    """`concurrency` keep-alive connections, each sending its next request when the last is answered."""
    return asyncio.run(_http_load(httpx.URL(url), json.dumps(body).encode(), concurrency, total))


async def _http_load(url: httpx.URL, body: bytes, concurrency: int, total: int) -> dict[str, float]:
    # A load generator should cost the machine as little as possible (the server shares its cores): plain
    # HTTP/1.1 over asyncio streams, one event loop, like wrk. Every answer is still read whole and checked.
    request = (
        f"POST /act HTTP/1.1\r\nhost: {url.host}:{url.port}\r\ncontent-type: application/json\r\n"
        f"content-length: {len(body)}\r\n\r\n"
    ).encode() + body
    latencies: list[float] = []
    timings: list[dict] = []
    remaining = total

    async def one(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> tuple[float, dict]:
        start = time.perf_counter()
        writer.write(request)
        status, payload = await read_http_response(reader)
        latency = time.perf_counter() - start
        if status != 200:
            raise RuntimeError(f"/act answered {status}: {payload[:300]!r}")
        return latency, json.loads(payload)["timing"]

    async def connection(streams: tuple[asyncio.StreamReader, asyncio.StreamWriter]) -> None:
        nonlocal remaining
        while remaining > 0:
            remaining -= 1
            latency, timing = await one(*streams)
            latencies.append(latency)
            timings.append(timing)

    streams = [await asyncio.open_connection(url.host, url.port) for _ in range(concurrency)]
    try:
        await asyncio.gather(*(one(*s) for s in streams[:2]))  # warm the server's path
        start = time.perf_counter()
        await asyncio.gather(*(connection(s) for s in streams))
        elapsed = time.perf_counter() - start
    finally:
        for _, writer in streams:
            writer.close()
    return summarise(
        latencies, elapsed, [t["sampler_ms"] for t in timings], [t["batch_rows"] for t in timings]
    )


def zenoh_load(endpoint: str, name: str, body: dict, concurrency: int, total: int) -> dict[str, float]:

    session = zenoh.open(zenoh_config(connect=[endpoint]))
    payload = json.dumps(body)
    key = ZenohKeys(name).query
    latencies: list[float] = []
    timings: list[dict] = []
    lock = threading.Lock()
    counter = [total]

    def one() -> tuple[float, dict]:
        start = time.perf_counter()
        replies = list(session.get(key, payload=payload, timeout=120))
        if len(replies) != 1 or replies[0].ok is None:
            raise RuntimeError(f"zenoh query got {len(replies)} replies")
        latency = time.perf_counter() - start
        return latency, json.loads(replies[0].ok.payload.to_bytes())["timing"]

    def worker() -> None:
        while True:
            with lock:
                if counter[0] <= 0:
                    return
                counter[0] -= 1
            latency, timing = one()
            with lock:
                latencies.append(latency)
                timings.append(timing)

    try:
        time.sleep(0.5)
        for _ in range(3):
            one()
        threads = [threading.Thread(target=worker) for _ in range(concurrency)]
        start = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        elapsed = time.perf_counter() - start
    finally:
        session.close()
    return summarise(
        latencies, elapsed, [t["sampler_ms"] for t in timings], [t["batch_rows"] for t in timings]
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m bench.http", description=__doc__.split("\n\n")[0])
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--depth", type=int, default=2)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--num-samples", type=int, default=32)
    parser.add_argument("--threads", type=int, default=2, help="ONNX Runtime threads of the server")
    parser.add_argument("--concurrency", default="1,8,64")
    parser.add_argument(
        "--max-delay-ms", type=float, default=2.0, help="the batching window with batching on"
    )
    parser.add_argument(
        "--requests", type=int, default=256, help="requests per measurement (at least 16 per HTTP client)"
    )
    parser.add_argument(
        "--rounds", type=int, default=2, help="HTTP rounds per level, batching on and off in turn"
    )
    parser.add_argument("--json", type=Path, default=Path("bench/results/http.json"))
    return parser


def _measure(args: argparse.Namespace, model: Path, body: dict, levels: list[int]) -> list[dict]:
    """Every level over HTTP with batching on and off (one server each, taking turns), then over Zenoh."""
    results: list[dict] = []
    zenoh_endpoint = f"tcp/127.0.0.1:{free_port()}"
    modes = {
        "on": [
            "--max-batch",
            "64",
            "--max-delay-ms",
            str(args.max_delay_ms),
            "--zenoh-listen",
            zenoh_endpoint,
        ],
        "off": ["--max-batch", "1", "--no-zenoh"],
    }
    servers = {
        mode: ServiceProcess(model, "--threads", str(args.threads), "--queue-limit", "4096", *extra)
        for mode, extra in modes.items()
    }
    try:
        for c in levels:
            total = max(args.requests, 16 * c)
            # Rounds in which the two servers take turns (the idle one waits on its socket): a drift in the
            # machine's load falls on both; each keeps its best round.
            best: dict[str, dict] = {}
            for _ in range(args.rounds):
                for mode, server in servers.items():
                    stats = http_load(server.url, body, c, total)
                    if mode not in best or stats["requests_per_s"] > best[mode]["requests_per_s"]:
                        best[mode] = stats
            for mode, stats in best.items():
                results.append({"transport": "http", "batching": mode, "concurrency": c, **stats})
                print(f"http batching {mode} c={c}: {stats['requests_per_s']:.1f} req/s, p50 "
                      f"{stats['p50_ms']:.2f} ms, p99 {stats['p99_ms']:.2f} ms", flush=True)  # fmt: skip
        for c in levels:
            total = max(args.requests, 4 * c)
            stats = zenoh_load(zenoh_endpoint, "bench", body, c, total)
            results.append({"transport": "zenoh-query", "batching": "on", "concurrency": c, **stats})
            print(f"zenoh query c={c}: {stats['requests_per_s']:.1f} req/s, p50 {stats['p50_ms']:.2f} ms, "
                  f"p99 {stats['p99_ms']:.2f} ms", flush=True)  # fmt: skip
    finally:
        for server in servers.values():
            server.stop()
    return results


def _targets(results: list[dict], levels: list[int], in_process_ms: float) -> dict[str, dict]:
    """The bars: batching's speed-up at the highest concurrency, the overhead over the sampler at concurrency 1."""

    def find(transport: str, mode: str, c: int) -> dict | None:
        return next((r for r in results if (r["transport"], r["batching"], r["concurrency"]) == (transport, mode, c)),
                    None)  # fmt: skip

    targets = {}
    on64, off64 = find("http", "on", max(levels)), find("http", "off", max(levels))
    if on64 and off64:
        ratio = on64["requests_per_s"] / off64["requests_per_s"]
        targets["batching_speedup_at_max_concurrency"] = {"value": ratio, "target": 3.0, "met": ratio >= 3.0}
        print(f"batching on / off at concurrency {max(levels)}: {ratio:.2f}x (target >= 3x: "
              f"{'met' if ratio >= 3 else 'MISSED'})")  # fmt: skip
    on1 = find("http", "on", 1)
    if on1:
        gap = on1["p50_ms"] - in_process_ms
        targets["p50_gap_at_concurrency_1_ms"] = {"value": gap, "target": 3.0, "met": gap <= 3.0}
        targets["overhead_p50_at_concurrency_1_ms"] = {
            "value": on1["overhead_p50_ms"],
            "target": 3.0,
            "met": on1["overhead_p50_ms"] <= 3.0,
        }
        print(f"p50 at concurrency 1 minus in-process sampler time: {gap:.2f} ms; p50 of (latency - the server's "
              f"sampler time for that request): {on1['overhead_p50_ms']:.2f} ms (target <= 3 ms: "
              f"{'met' if on1['overhead_p50_ms'] <= 3 else 'MISSED'})")  # fmt: skip
    return targets


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    levels = [int(c) for c in args.concurrency.split(",")]

    tmp = Path(tempfile.mkdtemp(prefix="irvs-bench-"))
    model = export_bench_model(tmp / "bench.onnx", args.width, args.depth, steps=args.steps,
                               num_samples=args.num_samples)  # fmt: skip
    rng = np.random.default_rng(0)
    body = {"observations": rng.standard_normal((1, 59)).round(4).tolist()}

    in_process_ms, merged_row_ms = in_process_reference(model, args.threads, body)
    print(
        f"in-process sampler, one request: median {in_process_ms:.2f} ms; per row in a 64-row call "
        f"{merged_row_ms:.2f} ms (merging can gain at most {in_process_ms / merged_row_ms:.2f}x)",
        flush=True,
    )
    results = _measure(args, model, body, levels)
    print(f"\n{args.width}x{args.depth} energy net, {args.steps} steps, {args.num_samples} chains, one-row requests, "
          f"server threads {args.threads}; in-process sampler {in_process_ms:.2f} ms per request")  # fmt: skip
    print_table(
        ["transport", "batching", "concurrency", "req/s", "p50 ms", "p99 ms", "sampler p50 ms", "overhead p50 ms",
         "batch rows p50"],
        [[r["transport"], r["batching"], r["concurrency"], r["requests_per_s"], r["p50_ms"], r["p99_ms"],
          r["sampler_p50_ms"], r["overhead_p50_ms"], r["batch_rows_p50"]] for r in results],
    )  # fmt: skip
    targets = _targets(results, levels, in_process_ms)
    write_json(
        args.json,
        {
            "benchmark": "http",
            "command": "python -m bench.http " + " ".join(argv if argv is not None else sys.argv[1:]),
            "net": {
                "width": args.width,
                "depth": args.depth,
                "steps": args.steps,
                "num_samples": args.num_samples,
            },
            "server_threads": args.threads,
            "in_process_sampler_ms": in_process_ms,
            "in_process_row_ms_in_64_row_call": merged_row_ms,
            "merge_gain_ceiling": in_process_ms / merged_row_ms,
            "machine": machine() | {"load_avg": os.getloadavg()},
            "results": results,
            "targets": targets,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
