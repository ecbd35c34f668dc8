"""The model repository under load: how long a hot swap takes, and what serving two models costs.

    python -m bench.repository --json bench/results/repository.json

Swaps: one `irvs-service --model-repository DIR --model-control-mode poll` process, --clients keep-alive
connections sending one-row /act requests without pause; every --gap-s a new version of the model is published
into DIR (`publish_version`: written into a hidden folder, then renamed into place) and the swap time is taken
from the rename to the first answer that names the new version. Every answer's status is counted (the bar: only
200s). Throughput: --rounds rounds, each a process serving one model alone, then a process serving two models
(two copies of it under two names) with the clients split evenly between them, the same --clients and
--requests; the ratio is the two-model process's requests/s over the one-model process's, both from this run.

The model is the README's didactic model's size (the `cpu` preset: a 128x2 energy net, 50 steps, 32 chains,
2-D observations and actions), untrained: speed does not depend on the weights. Clients run in this process on
the same cores as the service (plain HTTP/1.1 over asyncio streams, as bench.http's load), so the CPU flags and
the load average are recorded beside the figures.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import statistics
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx

from bench.common import (
    ServiceProcess,
    cpu_flags,
    cpu_seconds,
    export_bench_model,
    machine,
    print_table,
    read_http_response,
    write_json,
)
from service.protocol.repository import publish_version

OBS = [[0.1, -0.2]]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m bench.repository", description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument(
        "--clients", type=int, default=64, help="concurrent keep-alive connections (default 64)"
    )
    parser.add_argument(
        "--poll-s", type=float, default=1.0, help="--repository-poll-s of the swap run (default 1)"
    )
    parser.add_argument("--swaps", type=int, default=5, help="versions published in the swap run (default 5)")
    parser.add_argument("--gap-s", type=float, default=3.0, help="seconds between two publishes (default 3)")
    parser.add_argument(
        "--requests", type=int, default=2000, help="requests per throughput measurement (default 2000)"
    )
    parser.add_argument("--rounds", type=int, default=4, help="one-model / two-model rounds (default 4)")
    parser.add_argument("--threads", type=int, help="the service's --threads (default: every usable core)")
    # The model's size; the defaults are the README's didactic model (the cpu preset).
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--depth", type=int, default=2)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--num-samples", type=int, default=32)
    return parser


# ------------------------------------------------------------------------------------------------- load


class Load:
    """`clients` keep-alive connections on one asyncio loop in a thread of their own, each sending its next
    request when the last is answered; connection i asks models[i % len(models)]. Every answer is kept as
    (time.monotonic(), status, version). Runs until `stop()` or `total` answers."""

    def __init__(self, url: str, models: list[str], clients: int, total: int | None = None) -> None:
        self.url = httpx.URL(url)
        self.bodies = [json.dumps({"observations": OBS, "model": m}).encode() for m in models]
        self.clients, self.total = clients, total
        self.answers: list[tuple[float, int, int | None]] = []
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self.started = self.finished = 0.0

    def start(self) -> Load:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(600)

    def join(self) -> None:
        self._thread.join(3600)

    def first_answer_of(self, version: int, start: int) -> tuple[float | None, int]:
        """When the first answer from `version` at or after answer number `start` came (None: none yet), and
        where the next look may start."""
        stop = len(self.answers)
        for t, _, v in self.answers[start:stop]:
            if v == version:
                return t, stop
        return None, stop

    async def _connection(self, body: bytes) -> None:
        reader, writer = await asyncio.open_connection(self.url.host, self.url.port)
        request = (
            f"POST /act HTTP/1.1\r\nhost: {self.url.host}:{self.url.port}\r\ncontent-type: application/json\r\n"
            f"content-length: {len(body)}\r\n\r\n"
        ).encode() + body
        try:
            while not self._stop.is_set() and (self.total is None or len(self.answers) < self.total):
                writer.write(request)
                status, payload = await read_http_response(reader)
                version = json.loads(payload).get("version") if status == 200 else None
                if status != 200 and len(self.errors) < 20:
                    self.errors.append(f"{status}: {payload[:200]!r}")
                self.answers.append((time.monotonic(), status, version))
        finally:
            writer.close()

    async def _run(self) -> None:
        self.started = time.monotonic()
        await asyncio.gather(
            *(self._connection(self.bodies[i % len(self.bodies)]) for i in range(self.clients))
        )
        self.finished = time.monotonic()


def _service(root: Path, args: argparse.Namespace, *extra: str) -> ServiceProcess:
    threads = ["--threads", str(args.threads)] if args.threads else []
    return ServiceProcess(None, "--model-repository", str(root), "--no-zenoh", *threads, *extra)


# ------------------------------------------------------------------------------------------------ swaps


def measure_swaps(model: Path, work: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Publish --swaps versions under load; the time from each rename to the new version's first answer."""
    root = work / "swap-repository"
    root.mkdir()
    publish_version(root, "didactic", lambda path: shutil.copyfile(model, path))
    service = _service(root, args, "--model-control-mode", "poll", "--repository-poll-s", str(args.poll_s))
    swaps: list[float] = []
    try:
        load = Load(service.url, ["didactic"], args.clients).start()
        time.sleep(args.gap_s)
        for version in range(2, args.swaps + 2):
            publish_version(root, "didactic", lambda path: shutil.copyfile(model, path))
            landed = time.monotonic()  # the rename is publish_version's last step
            first, start, end = None, len(load.answers), landed + 60
            while first is None and time.monotonic() < end:
                first, start = load.first_answer_of(version, start)
                time.sleep(0.01)
            swaps.append(float("inf") if first is None else first - landed)
            time.sleep(max(args.gap_s - (time.monotonic() - landed), 0.0))
        load.stop()
    finally:
        service.stop()
    statuses: dict[str, int] = {}
    for _, status, _ in load.answers:
        statuses[str(status)] = statuses.get(str(status), 0) + 1
    versions = sorted({v for _, _, v in load.answers if v is not None})
    return {
        "poll_s": args.poll_s,
        "clients": args.clients,
        "swap_s": swaps,
        "swap_s_median": statistics.median(swaps),
        "swap_s_max": max(swaps),
        "bar_s": 2.0 + args.poll_s,
        "answers": len(load.answers),
        "statuses": statuses,
        "versions_seen": versions,
        "errors": load.errors,
    }


# ------------------------------------------------------------------------------------------- throughput


def _requests_per_s(root: Path, models: list[str], args: argparse.Namespace) -> dict[str, Any]:
    service = _service(root, args)
    try:
        Load(service.url, models, args.clients, total=2 * args.clients).start().join()  # warm the path
        cpu_before = cpu_seconds(service.proc.pid)
        load = Load(service.url, models, args.clients, total=args.requests).start()
        load.join()
        cpu_after = cpu_seconds(service.proc.pid)
    finally:
        service.stop()
    bad = sum(1 for _, status, _ in load.answers if status != 200)
    if bad:
        raise RuntimeError(f"{bad} answers were not 200 at saturation: {load.errors[:3]}")
    cpu = None if cpu_before is None or cpu_after is None else cpu_after - cpu_before
    return {
        "models": len(models),
        "requests": len(load.answers),
        "seconds": load.finished - load.started,
        "requests_per_s": len(load.answers) / (load.finished - load.started),
        # The service process's CPU seconds per answer: what the work costs, whatever share of the cores other
        # jobs on the machine left it.
        "service_cpu_ms_per_request": None if cpu is None else 1000 * cpu / len(load.answers),
    }


def measure_throughput(model: Path, work: Path, args: argparse.Namespace) -> dict[str, Any]:
    """Rounds of one model alone, then two models under an even mix, each in a fresh process."""
    one, two = work / "one", work / "two"
    for folder, names in ((one, ["a"]), (two, ["a", "b"])):
        folder.mkdir()
        for name in names:
            shutil.copyfile(model, folder / f"{name}.onnx")
    rows: list[dict[str, Any]] = []
    for round_ in range(args.rounds):
        for folder, names in ((one, ["a"]), (two, ["a", "b"])):
            row = _requests_per_s(folder, names, args)
            row["round"] = round_ + 1
            rows.append(row)
    alone = sum(r["requests"] for r in rows if r["models"] == 1) / sum(
        r["seconds"] for r in rows if r["models"] == 1
    )
    mixed = sum(r["requests"] for r in rows if r["models"] == 2) / sum(
        r["seconds"] for r in rows if r["models"] == 2
    )
    ratios = [rows[i + 1]["requests_per_s"] / rows[i]["requests_per_s"] for i in range(0, len(rows), 2)]
    cpu = {n: [r["service_cpu_ms_per_request"] for r in rows if r["models"] == n] for n in (1, 2)}
    known = all(v is not None for values in cpu.values() for v in values)
    return {
        "rows": rows,
        "one_model_requests_per_s": alone,
        "two_models_requests_per_s": mixed,
        "ratio": mixed / alone,
        "ratio_per_round": ratios,
        "ratio_per_round_median": statistics.median(ratios),
        # Requests per service CPU second, two models over one: the ratio at saturation on cores of its own.
        "cpu_ratio": statistics.mean(cpu[1]) / statistics.mean(cpu[2]) if known else None,
        "bar": 0.85,
    }


# ------------------------------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="irvs-bench-repository-") as tmp:
        work = Path(tmp)
        model = export_bench_model(
            work / "didactic.onnx", args.width, args.depth, steps=args.steps, num_samples=args.num_samples,
            obs_dim=2, act_dim=2, spectral_norm=False,
        )  # fmt: skip
        swaps = measure_swaps(model, work, args)
        throughput = measure_throughput(model, work, args)
    load_after = os.getloadavg()
    print(f"\nswap time (file renamed into place -> first answer of the new version), poll {args.poll_s:g} s, "
          f"{args.clients} clients")  # fmt: skip
    print_table(
        ["swap", "seconds", "bar (2 s + poll)"],
        [[i + 1, s, swaps["bar_s"]] for i, s in enumerate(swaps["swap_s"])],
    )
    print(
        f"answers during the swaps: {swaps['answers']} by status {swaps['statuses']}; versions {swaps['versions_seen']}"
    )
    print(
        f"\nthroughput at saturation ({args.clients} clients, {args.requests} one-row requests per measurement)"
    )
    print_table(
        ["round", "models", "requests/s", "service CPU ms/request"],
        [
            [r["round"], r["models"], r["requests_per_s"], r["service_cpu_ms_per_request"]]
            for r in throughput["rows"]
        ],
    )
    print(
        f"two models / one model: {throughput['ratio']:.3f} requests/s (per round "
        f"{', '.join(f'{r:.3f}' for r in throughput['ratio_per_round'])}; bar {throughput['bar']}), "
        f"{throughput['cpu_ratio'] or float('nan'):.3f} requests per service CPU second; "
        f"load average {load_before[0]:.2f} before, {load_after[0]:.2f} after; CPU flags "
        f"{' '.join(cpu_flags()) or 'none of the bf16/int8 ones'}"
    )
    ok = (
        swaps["swap_s_max"] <= swaps["bar_s"]
        and set(swaps["statuses"]) == {"200"}
        and throughput["ratio"] >= throughput["bar"]
    )
    if args.json:
        write_json(
            args.json,
            {
                "command": "python -m bench.repository" + (f" {' '.join(argv)}" if argv else ""),
                "machine": {
                    **machine(),
                    "cpu_flags": cpu_flags(),
                    "usable_cores": len(os.sched_getaffinity(0)),
                },
                "load_average_before": list(load_before),
                "load_average_after": list(load_after),
                "model": {
                    "width": args.width,
                    "depth": args.depth,
                    "steps": args.steps,
                    "num_samples": args.num_samples,
                },
                "swaps": swaps,
                "throughput": throughput,
                "bars_met": ok,
            },
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
