"""Deadline sampling under load: one-row /act requests with `deadline_ms` at a fixed concurrency, answered within
the deadline by stopping the chains early.

    python -m bench.deadline --deadlines 25,50,100 --concurrency 16 --json bench/results/deadline.json

One `irvs-service` process (`--threads`, batching on) serves an untrained model of the given size (speed does not
depend on the weights) whose card asks more Langevin steps than any deadline lets run, so every answer is a
stopped one. --concurrency keep-alive HTTP/1.1 connections (one asyncio loop in this process, on the same machine)
each send their next request when the last is answered: --requests per deadline, each with its own observation
row and seed, after a warm-up round. Latency is the client's, from writing the request to reading the whole
answer. "answered" counts 200s with actions; "lost" everything else (429 refused, 504 expired, any other status,
no answer within the deadline + 1 s), by status. "steps" is the service's own count (`timing.steps`) of the
Langevin steps the answer's sampler call ran. "loop CPU ms / request" is the CPU time of the service's event-loop
thread (HTTP parsing, validation, answers) and "service CPU ms / request" that of the whole service process
(the sampler included) over the deadline's requests, warm-up included; "CPU steal %" the share of the machine's
CPU time the hypervisor gave to others meanwhile (Linux: /proc).
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import (
    OBS_DIM,
    ServiceProcess,
    cpu_flags,
    cpu_jiffies,
    cpu_seconds,
    export_bench_model,
    machine,
    print_table,
    read_http_response,
    steal_percent,
    write_json,
)

# The bar: the p99 answer within the deadline plus this, none lost.
SLACK_MS = 5.0


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


async def _load(
    host: str, port: int, deadline_ms: float, concurrency: int, total: int, seed: int
) -> list[dict[str, Any]]:
    """`concurrency` connections in a closed loop; one record per request (status, latency, service timing)."""
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((total + concurrency, OBS_DIM)).round(4)
    bodies = [
        json.dumps({"observations": [row.tolist()], "deadline_ms": deadline_ms, "seed": seed + i}).encode()
        for i, row in enumerate(obs)
    ]
    head = f"POST /act HTTP/1.1\r\nhost: {host}:{port}\r\ncontent-type: application/json\r\n"
    timeout = deadline_ms / 1000 + 1.0
    records: list[dict[str, Any]] = []
    counter = iter(range(len(bodies)))

    async def one(streams: list[Any], body: bytes) -> dict[str, Any]:
        reader, writer = streams
        start = time.perf_counter()
        writer.write(f"{head}content-length: {len(body)}\r\n\r\n".encode() + body)
        try:
            status, payload = await asyncio.wait_for(read_http_response(reader), timeout)
        except (TimeoutError, asyncio.IncompleteReadError, ConnectionError):
            # No answer in time: a fresh connection for this client's next request.
            writer.close()
            streams[:] = await asyncio.open_connection(host, port)
            return {"status": "none", "latency_ms": (time.perf_counter() - start) * 1000}
        latency_ms = (time.perf_counter() - start) * 1000
        record: dict[str, Any] = {"status": status, "latency_ms": latency_ms}
        if status == 200:
            answer = json.loads(payload)
            if len(answer.get("actions") or []) != 1:
                record["status"] = "no actions"
            timing = answer["timing"]
            record.update(
                steps=timing["steps"],
                queue_ms=timing["queue_ms"],
                sampler_ms=timing["sampler_ms"],
                batch_rows=timing["batch_rows"],
            )
        return record

    async def client(streams: list[Any], measured: bool, count: int | None) -> None:
        sent = 0
        while count is None or sent < count:
            i = next(counter, None)
            if i is None:
                return
            record = await one(streams, bodies[i])
            sent += 1
            if measured:
                records.append(record)

    connections = [list(await asyncio.open_connection(host, port)) for _ in range(concurrency)]
    try:
        # Warm-up: every client once (the sampler measures its step time at the shapes merging gives).
        await asyncio.gather(*(client(c, False, 1) for c in connections))
        await asyncio.gather(*(client(c, True, None) for c in connections))
    finally:
        for _, writer in connections:
            writer.close()
    return records


def _cell(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def summarise(deadline_ms: float, records: list[dict[str, Any]], full_steps: int) -> dict[str, Any]:
    answered = [r for r in records if r["status"] == 200]
    lost = Counter(str(r["status"]) for r in records if r["status"] != 200)
    lat = np.asarray([r["latency_ms"] for r in answered]) if answered else np.zeros(1)
    steps = np.asarray([r["steps"] for r in answered]) if answered else np.zeros(1)
    p99 = float(np.percentile(lat, 99))
    outside = [r["latency_ms"] - r["queue_ms"] - r["sampler_ms"] for r in answered]
    return {
        "deadline_ms": deadline_ms,
        "requests": len(records),
        "answered": len(answered),
        "lost": sum(lost.values()),
        "lost_by_status": dict(lost),
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": p99,
        "max_ms": float(lat.max()),
        "p99_over_deadline_ms": p99 - deadline_ms,
        "within_deadline": float(np.mean(lat <= deadline_ms)) if answered else 0.0,
        "steps_p50": float(np.percentile(steps, 50)),
        "steps_min": int(steps.min()),
        "steps_max": int(steps.max()),
        "full_steps": full_steps,
        "queue_ms_p50": float(np.median([r["queue_ms"] for r in answered])) if answered else 0.0,
        "sampler_ms_p50": float(np.median([r["sampler_ms"] for r in answered])) if answered else 0.0,
        "batch_rows_p50": float(np.median([r["batch_rows"] for r in answered])) if answered else 0.0,
        # Latency outside the batcher (transport, parsing, the event loop): the client's time less the service's
        # queue and sampler times of the same request.
        "outside_ms_p50": float(np.median(outside)) if answered else 0.0,
        "outside_ms_p99": float(np.percentile(outside, 99)) if answered else 0.0,
        "bar_met": bool(answered) and not lost and p99 <= deadline_ms + SLACK_MS,
        # The slowest answers as the client and the service saw them (where a tail comes from).
        "slowest": sorted(answered, key=lambda r: -r["latency_ms"])[:5],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.deadline", description=__doc__.split("\n\n")[0])
    parser.add_argument("--width", type=int, default=256)
    parser.add_argument("--depth", type=int, default=2)
    parser.add_argument(
        "--steps", type=int, default=500, help="the card's Langevin steps (more than any deadline lets run)"
    )
    parser.add_argument("--num-samples", type=int, default=32, help="chains per state")
    parser.add_argument("--deadlines", default="25,50,100", help="comma-separated deadline_ms")
    parser.add_argument("--concurrency", type=int, default=16)
    parser.add_argument("--requests", type=int, default=400, help="measured requests per deadline")
    parser.add_argument("--threads", type=int, default=2, help="irvs-service --threads")
    parser.add_argument("--max-delay-ms", type=float, default=2.0, help="irvs-service --max-delay-ms")
    parser.add_argument(
        "--deadline-window", type=float, default=0.25, help="irvs-service --deadline-window (0: off)"
    )
    parser.add_argument("--json", type=Path, default=Path("bench/results/deadline.json"))
    args = parser.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="irvs-bench-"))
    model = export_bench_model(tmp / "bench.onnx", args.width, args.depth, steps=args.steps,
                               num_samples=args.num_samples)  # fmt: skip
    load_start = os.getloadavg()
    service = ServiceProcess(
        model, "--no-zenoh", "--threads", str(args.threads), "--max-batch", str(max(args.concurrency, 1)),
        "--max-delay-ms", str(args.max_delay_ms), "--deadline-window", str(args.deadline_window),
        "--max-work-gflop", "1e9",
    )  # fmt: skip
    results = []
    pid = service.proc.pid
    # This process imported torch for the export (~2x10^5 objects): a full collection of them mid-round pauses
    # every client for ~100 ms, which would read as the service's latency. Frozen, collections walk only the
    # rounds' own objects (unfrozen at the end: a caller's process goes on as it was).
    gc.collect()
    gc.freeze()
    try:
        for i, deadline_ms in enumerate(_floats(args.deadlines)):
            loop_before, all_before, jiffies_before = cpu_seconds(pid, pid), cpu_seconds(pid), cpu_jiffies()
            records = asyncio.run(
                _load("127.0.0.1", service.port, deadline_ms, args.concurrency, args.requests, 1000 * i)
            )
            loop_after, all_after, jiffies_after = cpu_seconds(pid, pid), cpu_seconds(pid), cpu_jiffies()
            results.append(summarise(deadline_ms, records, args.steps))
            r = results[-1]
            r["steal_percent"] = steal_percent(jiffies_before, jiffies_after)
            served = len(records) + args.concurrency  # the warm-up round too
            for key, before, after in (("loop", loop_before, loop_after), ("service", all_before, all_after)):
                r[f"{key}_cpu_ms_per_request"] = (
                    None if before is None or after is None else 1000 * (after - before) / served
                )
            print(f"deadline {deadline_ms:g} ms: p99 {r['p99_ms']:.1f} ms, {r['answered']} answered, "
                  f"{r['lost']} lost", flush=True)  # fmt: skip
    finally:
        gc.unfreeze()
        service.stop()
    load_end = os.getloadavg()
    flags = cpu_flags()
    print(
        f"\n{args.width}x{args.depth} energy net, {args.num_samples} chains, card steps {args.steps}, one-row "
        f"requests at concurrency {args.concurrency}, service threads {args.threads}, --max-delay-ms "
        f"{args.max_delay_ms:g}, --deadline-window {args.deadline_window:g}; load average {load_start[0]:.2f} -> {load_end[0]:.2f}; CPU flags: "
        f"{' '.join(flags) or 'none of amx/avx512/avx_vnni'}"
    )
    print_table(
        ["deadline ms", "p50 ms", "p99 ms", "p99 - deadline", "max ms", "answered", "lost", "steps p50 [min-max]",
         "rows/call p50", "loop CPU ms / request", "service CPU ms / request", "CPU steal %",
         f"p99 <= deadline + {SLACK_MS:g}, 0 lost"],
        [[r["deadline_ms"], r["p50_ms"], r["p99_ms"], r["p99_over_deadline_ms"], r["max_ms"], r["answered"],
          f"{r['lost']} {r['lost_by_status'] or ''}".strip(), f"{r['steps_p50']:g} [{r['steps_min']}-{r['steps_max']}]",
          r["batch_rows_p50"], _cell(r["loop_cpu_ms_per_request"]), _cell(r["service_cpu_ms_per_request"]),
          _cell(r["steal_percent"], 1),
          "yes" if r["bar_met"] else "no"] for r in results],
    )  # fmt: skip
    write_json(
        args.json,
        {
            "benchmark": "deadline",
            "machine": {**machine(), "cpu_flags": flags, "load_start": load_start, "load_end": load_end},
            "model": {
                "width": args.width,
                "depth": args.depth,
                "steps": args.steps,
                "num_samples": args.num_samples,
            },
            "concurrency": args.concurrency,
            "requests": args.requests,
            "threads": args.threads,
            "max_delay_ms": args.max_delay_ms,
            "deadline_window": args.deadline_window,
            "slack_ms": SLACK_MS,
            "results": results,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
