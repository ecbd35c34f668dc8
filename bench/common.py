"""Shared benchmark helpers: an untrained model of a given size exported through the trainer's own exporter,
the fp32 GEMM roofline, table printing."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import platform
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import onnx
import onnxruntime
import onnxruntime as ort
from onnx import TensorProto, helper

from service.protocol.normalization import Normalization
from service.protocol.sampler import SamplerSpec
from trainer.config import NetworkConfig, TrainConfig

# FrankaKitchen's sizes: 59-D observations, 9-D joint-velocity actions.
OBS_DIM, ACT_DIM = 59, 9


def build_policy(
    width: int,
    depth: int,
    *,
    algo: str = "irvs",
    steps: int = 100,
    num_samples: int = 64,
    obs_dim: int = OBS_DIM,
    act_dim: int = ACT_DIM,
    seed: int = 0,
    spectral_norm: bool = True,
):
    """An untrained (random-weight) policy of the given size; speed does not depend on the weights."""
    # torch only where a benchmark builds a model (here and in export_bench_model): the serving benchmarks and
    # their service processes import this module and never need it.
    import torch

    from trainer.algos import build_algorithm
    from trainer.run import DatasetInfo, TrainedPolicy

    torch.manual_seed(seed)
    config = TrainConfig(
        algo=algo,
        network=NetworkConfig(width=width, depth=depth, spectral_norm=spectral_norm),
        inference=SamplerSpec(steps=steps, num_samples=num_samples),
    )
    norm = Normalization(
        obs_mean=(0.0,) * obs_dim, obs_std=(1.0,) * obs_dim, action_low=(-1.0,) * act_dim,
        action_high=(1.0,) * act_dim, return_low=0.0, return_high=4.0,
    )  # fmt: skip
    algorithm = build_algorithm(config, obs_dim, act_dim, norm)
    with torch.no_grad():  # one forward materialises the spectral-norm estimates
        algorithm.net(torch.zeros(1, obs_dim), torch.zeros(1, 2, algorithm.y_dim))
    algorithm.eval()
    info = DatasetInfo(
        dataset_id="bench/random-v0",
        source="none",
        env_id=None,
        obs_dim=obs_dim,
        act_dim=act_dim,
        horizon=280,
    )
    return TrainedPolicy(config, algorithm, norm, info, 0, Path("bench"))


def export_bench_model(out: Path, width: int, depth: int, **kwargs: Any) -> Path:
    # torch: see build_policy.
    from trainer.export import export_policy

    return export_policy(build_policy(width, depth, **kwargs), out)


def gemm_roofline(
    threads: int, m: int = 4096, k: int = 2048, n: int = 2048, repeats: int = 3
) -> dict[str, float]:
    """fp32 GFLOP/s of numpy's and ONNX Runtime's GEMM on [m, k] x [k, n] (best of `repeats`)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((m, k), dtype=np.float32)
    b = rng.standard_normal((k, n), dtype=np.float32)
    flops = 2.0 * m * k * n

    def best(fn) -> float:
        fn()
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return flops / min(times) / 1e9

    graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["c"])], "gemm",
        [helper.make_tensor_value_info("a", TensorProto.FLOAT, [m, k]),
         helper.make_tensor_value_info("b", TensorProto.FLOAT, [k, n])],
        [helper.make_tensor_value_info("c", TensorProto.FLOAT, [m, n])],
    )  # fmt: skip
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    session = ort.InferenceSession(proto.SerializeToString(), options, providers=["CPUExecutionProvider"])
    _ = onnx  # the graph is built with onnx.helper
    return {
        "numpy": best(lambda: a @ b),
        "onnxruntime": best(lambda: session.run(None, {"a": a, "b": b})),
    }


def machine() -> dict[str, Any]:
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "onnxruntime": onnxruntime.__version__,
    }


def print_table(headers: list[str], rows: list[list[Any]]) -> None:
    cells = [[str(h) for h in headers]] + [[_fmt(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    for j, row in enumerate(cells):
        print("  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)))
        if j == 0:
            print("  ".join("-" * w for w in widths))


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 100 else f"{value:.0f}"
    return str(value)


def write_json(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2) + "\n")
    print(f"wrote {path}")


def cpu_seconds(pid: int, thread: int | None = None) -> float | None:
    """CPU seconds (user + system) a process, or one of its threads, has used so far, from /proc (Linux);
    None where /proc does not tell. A process's main thread is `thread=pid` (the service's event loop)."""
    path = Path(f"/proc/{pid}/task/{thread}/stat" if thread is not None else f"/proc/{pid}/stat")
    try:
        fields = path.read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def context_switches(pid: int) -> int | None:
    """Context switches (voluntary and not) of all a process's threads so far, from /proc (Linux); None where
    /proc does not tell. Each is a thread going to sleep or being put aside: a wakeup that takes the GIL."""
    total = 0
    try:
        for status in Path(f"/proc/{pid}/task").glob("*/status"):
            with contextlib.suppress(OSError):  # a thread that ended meanwhile
                total += sum(
                    int(line.split()[1])
                    for line in status.read_text().splitlines()
                    if "ctxt_switches" in line
                )
    except OSError:
        return None
    return total


def cpu_jiffies() -> tuple[int, int] | None:
    """(steal, total) clock ticks of all CPUs so far, from /proc/stat (Linux); None where it does not tell. Steal
    is time the hypervisor ran something else while this machine's CPUs wanted to run: over an interval,
    `steal_percent(before, after)` says how much of the machine a latency figure did not have."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    # user nice system idle iowait irq softirq steal (guest time is inside user and nice)
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


def steal_percent(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """The CPU steal between two `cpu_jiffies` readings, in percent of all CPU time (None where unknown)."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return 100.0 * (after[0] - before[0]) / (after[1] - before[1])


def cpu_flags() -> list[str]:
    """The CPU flags that decide reduced-precision speed, as /proc/cpuinfo lists them (recorded beside figures)."""
    wanted = ("amx_bf16", "amx_int8", "amx_tile", "avx512_bf16", "avx512_vnni", "avx512f", "avx_vnni")
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                return [flag for flag in wanted if flag in have]
    except OSError:
        pass
    return []


async def read_http_response(reader: asyncio.StreamReader) -> tuple[int, bytes]:
    """One HTTP/1.1 answer off an asyncio stream: (status, body); the body by content-length."""
    head = await reader.readuntil(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split(" ", 2)[1])
    headers = dict(line.split(":", 1) for line in lines[1:] if ":" in line)
    length = next((v for k, v in headers.items() if k.strip().lower() == "content-length"), None)
    if length is None:
        raise RuntimeError("the server answered without content-length (chunked answers are not expected)")
    return status, await reader.readexactly(int(length))


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ServiceProcess:
    """`irvs-service` in a process of its own on a free loopback port, returned once /readyz answers 200.

    `capture` pipes its stdout/stderr (read them after `stop` or `proc.communicate`); otherwise they are inherited.
    """

    def __init__(
        self, model: Path | None, *args: str, capture: bool = False, root: Path | None = None
    ) -> None:
        """`model`: the --model file (None: `args` say what to serve, e.g. --model-repository DIR); `root`: run
        the service of another checkout of the project (a before/after comparison)."""
        root = root or Path(__file__).resolve().parents[1]
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        pipe = subprocess.PIPE if capture else None
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", *(["--model", str(model)] if model is not None else []),
             "--port", str(self.port), "--log-level", "warning", *args],
            cwd=root, stdout=pipe, stderr=pipe, text=True, env={**os.environ, "PYTHONPATH": str(root)},
        )  # fmt: skip
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                err = self.proc.stderr.read()[-2000:] if capture and self.proc.poll() is not None else ""
                self.stop()
                raise RuntimeError(f"irvs-service did not become ready {err}".strip())
            time.sleep(0.1)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
