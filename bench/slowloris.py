"""Health probes under a slow-body flood, against a real `irvs-service` process on loopback.

    python -m bench.slowloris --model models/kitchen.onnx [--connections 2000] [--seconds 60] \\
        [--json bench/results/slowloris.json]

`--connections` clients each send `POST /act` with `Content-Length: 100000` and then one byte of body every
`--drip-s` seconds; a client whose connection the server closes (evicted past --max-connections, or too slow for
--min-body-rate) reconnects at once, so the flood stays at full strength for `--seconds`. Meanwhile `/healthz` and
`/readyz` are each asked every `--probe-every-s` seconds on a fresh connection from another process than the
flood's (`--processes` of them), as an orchestrator asks, on the service's health port (`--health-port`, what the
image and manifests probe) and, for comparison, on the main port the flood hits; a probe counts as answered when
it gets 200 within `--probe-timeout-s` (the bar, on the health port: every one). Prints a table and writes
JSON with the probe latencies, the flood's connects and what the server answered them, the CPU flags and load
averages. The service runs with its defaults (`--no-zenoh`, a free `--health-port`).
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import os
import resource
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from bench.common import (
    ServiceProcess,
    cpu_flags,
    free_port,
    machine,
    print_table,
    read_http_response,
    write_json,
)

HEAD = b"POST /act HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ncontent-length: 100000\r\n\r\n"


class Flood:
    """Slow-body clients that reconnect whenever the server closes them."""

    def __init__(self, port: int, drip_s: float) -> None:
        self.port, self.drip_s = port, drip_s
        self.connects = 0
        self.failed_connects = 0
        self.answers: dict[str, int] = {}
        self.open = 0
        self.peak_open = 0

    async def client(self, stop: asyncio.Event) -> None:
        while not stop.is_set():
            try:
                reader, writer = await asyncio.open_connection("127.0.0.1", self.port)
            except OSError:
                self.failed_connects += 1
                await asyncio.sleep(0.05)
                continue
            self.connects += 1
            self.open += 1
            self.peak_open = max(self.peak_open, self.open)
            try:
                writer.write(HEAD + b"{")
                closed = asyncio.ensure_future(reader.read(1024))
                while not stop.is_set():
                    done, _ = await asyncio.wait({closed}, timeout=self.drip_s)
                    if done:
                        answer = closed.result()
                        key = answer.split(b" ", 2)[1].decode() if answer.startswith(b"HTTP/") else "closed"
                        self.answers[key] = self.answers.get(key, 0) + 1
                        break
                    writer.write(b" ")
                closed.cancel()
            except (OSError, asyncio.IncompleteReadError):
                self.answers["reset"] = self.answers.get("reset", 0) + 1
            finally:
                self.open -= 1
                writer.close()


async def probe(port: int, path: str, timeout_s: float) -> tuple[int | str, float]:
    start = time.perf_counter()
    try:
        async with asyncio.timeout(timeout_s):
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            try:
                writer.write(f"GET {path} HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n".encode())
                status, _ = await read_http_response(reader)
            finally:
                writer.close()
    except TimeoutError:
        return "timeout", 1000 * (time.perf_counter() - start)
    except (OSError, asyncio.IncompleteReadError, RuntimeError) as exc:
        return type(exc).__name__, 1000 * (time.perf_counter() - start)
    return status, 1000 * (time.perf_counter() - start)


async def _flood(port: int, connections: int, drip_s: float, seconds: float) -> dict[str, Any]:
    flood = Flood(port, drip_s)
    stop = asyncio.Event()
    clients = [asyncio.ensure_future(flood.client(stop)) for _ in range(connections)]
    await asyncio.sleep(seconds)
    stop.set()
    await asyncio.gather(*clients, return_exceptions=True)
    return {
        "connects": flood.connects,
        "failed_connects": flood.failed_connects,
        "peak_open": flood.peak_open,
        "answers": flood.answers,
    }


def _flood_process(port: int, connections: int, drip_s: float, seconds: float, out: Any) -> None:
    """One flood process: its share of the clients, for `seconds`; its counts put on `out`."""
    out.put(asyncio.run(_flood(port, connections, drip_s, seconds)))


async def _probes(
    ports: dict[str, int], args: argparse.Namespace
) -> dict[str, list[tuple[int | str, float]]]:
    """Each probe path on each port (`{label: port}`), every --probe-every-s seconds, all at once."""
    targets = [(label, port, path) for label, port in ports.items() for path in ("/healthz", "/readyz")]
    results: dict[str, list[tuple[int | str, float]]] = {f"{label} {path}": [] for label, _, path in targets}
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        tick = time.monotonic()
        answers = await asyncio.gather(
            *(probe(port, path, args.probe_timeout_s) for _, port, path in targets)
        )
        for key, answer in zip(results, answers, strict=True):
            results[key].append(answer)
        await asyncio.sleep(max(0.0, args.probe_every_s - (time.monotonic() - tick)))
    return results


def soak(port: int, probe_ports: dict[str, int], args: argparse.Namespace) -> dict[str, Any]:
    """The flood in processes of its own (a client that shares the probes' event loop would time its own lag),
    the probes here, as an orchestrator asks from elsewhere."""
    context = multiprocessing.get_context("spawn")
    out = context.Queue()
    shares = [len(range(i, args.connections, args.processes)) for i in range(args.processes)]
    workers = [
        context.Process(
            target=_flood_process, args=(port, share, args.drip_s, args.ramp_s + args.seconds + 1.0, out)
        )
        for share in shares
    ]
    for worker in workers:
        worker.start()
    time.sleep(args.ramp_s)  # the flood at full strength before the first probe
    results = asyncio.run(_probes(probe_ports, args))
    counts = [out.get(timeout=120) for _ in workers]
    for worker in workers:
        worker.join(60)
    answers: dict[str, int] = {}
    for c in counts:
        for key, value in c["answers"].items():
            answers[key] = answers.get(key, 0) + value
    probes = {}
    for path, measured in results.items():
        ms = [m for _, m in measured]
        ok = sum(status == 200 and m <= 1000 * args.probe_timeout_s for status, m in measured)
        statuses: dict[str, int] = {}
        for status, _ in measured:
            statuses[str(status)] = statuses.get(str(status), 0) + 1
        probes[path] = {
            "probes": len(measured),
            "ok_within_bound": ok,
            "statuses": statuses,
            "median_ms": statistics.median(ms),
            "p99_ms": sorted(ms)[max(0, int(0.99 * len(ms)) - 1)],
            "max_ms": max(ms),
        }
    connects = sum(c["connects"] for c in counts)
    return {
        "probes": probes,
        "flood": {
            "connections": args.connections,
            "processes": args.processes,
            "connects": connects,
            "connects_per_s": connects / (args.seconds + args.ramp_s + 1.0),
            "failed_connects": sum(c["failed_connects"] for c in counts),
            "peak_open": sum(c["peak_open"] for c in counts),
            "answers": answers,
        },
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.slowloris", description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, required=True, help="the model the service serves")
    parser.add_argument("--connections", type=int, default=2000, help="slow-body clients, each reconnecting")
    parser.add_argument("--seconds", type=float, default=60.0, help="how long the probes run under the flood")
    parser.add_argument("--ramp-s", type=float, default=5.0, help="flood time before the first probe")
    parser.add_argument("--drip-s", type=float, default=5.0, help="seconds between two bytes of a slow body")
    parser.add_argument("--processes", type=int, default=2, help="processes the flood's clients run in")
    parser.add_argument("--probe-every-s", type=float, default=0.5, help="seconds between probe rounds")
    parser.add_argument("--probe-timeout-s", type=float, default=1.0, help="the bar: a 200 within this")
    parser.add_argument("--json", type=Path, default=Path("bench/results/slowloris.json"))
    args = parser.parse_args(argv)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    need = args.connections + 256
    if soft != resource.RLIM_INFINITY and soft < need:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(need, hard), hard))  # the flood's own sockets
    load_start = os.getloadavg()
    health_port = free_port()
    svc = ServiceProcess(args.model, "--no-zenoh", "--health-port", str(health_port), capture=True)
    try:
        measured = soak(svc.port, {"health port": health_port, "main port": svc.port}, args)
    finally:
        svc.stop()
    load_end = os.getloadavg()
    rows = [
        [
            path,
            r["probes"],
            f"{r['ok_within_bound']}/{r['probes']}",
            ", ".join(f"{k}: {v}" for k, v in r["statuses"].items()),
            r["median_ms"],
            r["p99_ms"],
            r["max_ms"],
        ]
        for path, r in measured["probes"].items()
    ]
    flood = measured["flood"]
    print(
        f"\n{args.connections} slow-body clients for {args.seconds:g} s (+{args.ramp_s:g} s ramp), reconnecting: "
        f"{flood['connects']} connects ({flood['connects_per_s']:.0f}/s), server answers "
        f"{flood['answers']}; load average {load_start[0]:.1f} -> {load_end[0]:.1f}"
    )
    print_table(
        [
            "probe",
            "count",
            f"200 within {args.probe_timeout_s:g} s",
            "statuses",
            "median ms",
            "p99 ms",
            "max ms",
        ],
        rows,
    )
    write_json(
        args.json,
        {
            "benchmark": "slowloris",
            "command": "python -m bench.slowloris " + " ".join(argv if argv is not None else sys.argv[1:]),
            "machine": {
                **machine(),
                "cpu_flags": cpu_flags(),
                "load_start": load_start,
                "load_end": load_end,
            },
            "model": str(args.model),
            "settings": {k: v for k, v in vars(args).items() if k not in ("model", "json")},
            **measured,
        },
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
