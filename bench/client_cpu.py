"""The client's own CPU per `/act` request: what a robot's process spends to ask, by HTTP library.

    python -m bench.client_cpu --json bench/results/client-cpu.json

One `irvs-service` (`--threads 1 --no-zenoh`) serves `models/kitchen.onnx`; this process sends one-row requests
one after another on one kept-alive connection, `--requests` per client after a warm-up, and reads its own CPU
time (user + system) around them. Rows: the project's clients (`HttpPolicy`: urllib3, `AsyncHttpPolicy`: httpx
on asyncio), and the bare libraries posting the same JSON bytes (no request building or answer parsing), so the
table says what the library costs and what the client adds. At 12.5 Hz a robot asks 12.5 times a second; a fleet
of N robots in one load generator pays N times that (docs/benchmarks.md, "A fleet at control rate").
"""

from __future__ import annotations

import argparse
import asyncio
import http.client
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import urllib3

from bench.common import ServiceProcess, cpu_flags, machine, print_table, write_json
from clients.http import AsyncHttpPolicy, HttpPolicy
from clients.policy import SamplerSettings, build_request

ROOT = Path(__file__).resolve().parents[1]


def _own_cpu() -> float:
    times = os.times()
    return times.user + times.system


def per_request(cpu: float, wall: float, requests: int) -> dict[str, float]:
    """Per request since (`cpu`, `wall`): this process's CPU and the wall time, ms."""
    return {
        "cpu_ms": 1e3 * (_own_cpu() - cpu) / requests,
        "wall_ms": 1e3 * (time.perf_counter() - wall) / requests,
    }


def measure(call: Callable[[], Any], requests: int) -> dict[str, float]:
    """`per_request` over `requests` calls after 20 warm-up calls."""
    for _ in range(20):
        call()
    cpu, wall = _own_cpu(), time.perf_counter()
    for _ in range(requests):
        call()
    return per_request(cpu, wall, requests)


def run(args: argparse.Namespace) -> dict[str, Any]:
    service = ServiceProcess(args.model, "--threads", "1", "--no-zenoh")
    rows: dict[str, dict[str, float]] = {}
    try:
        obs = np.full((1, 81), 0.1, dtype=np.float32)
        settings = {"steps": args.steps}
        body = json.dumps(build_request(obs, SamplerSettings(**settings)), separators=(",", ":")).encode()
        headers = {"Content-Type": "application/json"}

        with HttpPolicy(service.url) as policy:
            rows["HttpPolicy (urllib3)"] = measure(lambda: policy.infer(obs, **settings), args.requests)

        async def async_rows() -> dict[str, float]:
            async with AsyncHttpPolicy(service.url) as client:
                for _ in range(20):
                    await client.infer(obs, **settings)
                cpu, wall = _own_cpu(), time.perf_counter()
                for _ in range(args.requests):
                    await client.infer(obs, **settings)
                return per_request(cpu, wall, args.requests)

        rows["AsyncHttpPolicy (httpx, asyncio)"] = asyncio.run(async_rows())

        with httpx.Client(base_url=service.url) as client:
            rows["httpx.Client, bare post"] = measure(
                lambda: client.post("/act", content=body, headers=headers), args.requests
            )
        pool = urllib3.HTTPConnectionPool("127.0.0.1", service.port, maxsize=1, retries=False)
        rows["urllib3, bare post"] = measure(
            lambda: pool.request("POST", "/act", body=body, headers=headers), args.requests
        )
        pool.close()
        conn = http.client.HTTPConnection("127.0.0.1", service.port)

        def stdlib() -> None:
            conn.request("POST", "/act", body=body, headers=headers)
            conn.getresponse().read()

        rows["http.client, bare post"] = measure(stdlib, args.requests)
        conn.close()
    finally:
        service.stop()
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.client_cpu", description=__doc__.split("\n\n")[0])
    p.add_argument("--model", type=Path, default=ROOT / "models" / "kitchen.onnx")
    p.add_argument("--requests", type=int, default=1000, help="measured requests per client")
    p.add_argument("--steps", type=int, default=2, help="Langevin steps each request asks")
    p.add_argument("--json", type=Path, default=Path("bench/results/client-cpu.json"))
    args = p.parse_args(argv)
    load_start = os.getloadavg()
    rows = run(args)
    httpx_cpu = rows["httpx.Client, bare post"]["cpu_ms"]
    table = [
        [name, f"{r['cpu_ms']:.3f}", f"{r['wall_ms']:.3f}", f"{r['cpu_ms'] / httpx_cpu:.2f}"]
        for name, r in rows.items()
    ]
    print_table(["client", "client CPU ms/request", "wall ms/request", "CPU vs bare httpx"], table)
    write_json(
        args.json,
        {
            "benchmark": "client_cpu",
            "command": "python -m bench.client_cpu " + " ".join(sys.argv[1:] if argv is None else argv),
            "machine": {
                **machine(),
                "cpu_flags": cpu_flags(),
                "load_start": list(load_start),
                "load_end": list(os.getloadavg()),
            },
            "settings": {"model": str(args.model), "requests": args.requests, "steps": args.steps},
            "rows": rows,
        },
    )
    print(
        f"CPU flags: {', '.join(cpu_flags()) or 'none of amx/avx512/avx_vnni'}; load average {load_start[0]:.2f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
