"""The GPU check: where a CUDA GPU exists, the paper preset's training speed and the 512x8 model's serving speed on
it, beside the CPU in the same run; where none exists, it says so, writes that into its JSON and exits 0.

    python -m bench.gpu --json bench/results/gpu.json
    python -m bench.gpu --train-steps 50 --sizes 64x512 --cpu-rounds 0   # a shorter look

Training: `trainer fit`'s own step (trainer.fit.Trainer.train_step) on the paper preset (512x8 spectral-norm net,
batch 512, 8 counter-examples from 100-step chains, bf16 autocast where the GPU supports it) on a generated
didactic dataset, steps/s over `--train-steps` steps after a warm-up; the CPU trains `--cpu-train-steps` of the
same steps. Serving: the service's sampler (service.sampler.Sampler) on the 512x8 model at each BxN (states x
chains) for `--steps` Langevin steps, on `--device cuda` (ONNX Runtime's CUDA provider) and on the CPU: actions/s
and GFLOP/s (forward + input-gradient FLOPs of every chain step), against the GPU's dense fp32 and TF32 GEMM
rates measured here with torch and, for GPUs it knows, the datasheet peaks.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
import torch

from bench.common import OBS_DIM, cpu_flags, export_bench_model, machine, print_table, write_json
from service.model import load_model
from service.protocol.host import available_cores
from service.sampler import Sampler
from trainer.config import merge, preset
from trainer.datagen.didactic import generate_didactic
from trainer.fit import Trainer

DEFAULT_SIZES = "1x64,16x64,64x64,64x512"
# Dense (no sparsity) fp32 and TF32 peaks in TFLOP/s from NVIDIA's datasheets, by a substring of the device name.
DATASHEET_TFLOPS: dict[str, dict[str, float]] = {
    "H100 PCIe": {"fp32": 51.2, "tf32": 378.0},
    "H100": {"fp32": 66.9, "tf32": 494.7},  # SXM5
    "H200": {"fp32": 66.9, "tf32": 494.7},
    "A100": {"fp32": 19.5, "tf32": 156.0},
}


def what_is_here() -> dict[str, Any]:
    """What this machine offers: torch's CUDA device (or why none) and ONNX Runtime's providers."""
    providers = ort.get_available_providers()
    found: dict[str, Any] = {
        "torch": torch.__version__,
        "torch_cuda": torch.version.cuda,
        "torch_gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
        "onnxruntime": ort.__version__,
        "onnxruntime_providers": providers,
        "onnxruntime_cuda": "CUDAExecutionProvider" in providers,
    }
    return found


def datasheet_peak(name: str) -> dict[str, float] | None:
    for key, peak in DATASHEET_TFLOPS.items():
        if key in name:
            return peak
    return None


def gemm_tflops(size: int = 8192, repeats: int = 5) -> dict[str, float]:
    """Best fp32 and TF32 [size]^3 torch matmul rates on the GPU, in TFLOP/s."""
    a = torch.randn(size, size, device="cuda")
    b = torch.randn(size, size, device="cuda")
    rates = {}
    previous = torch.backends.cuda.matmul.allow_tf32
    try:
        for name, tf32 in (("fp32", False), ("tf32", True)):
            torch.backends.cuda.matmul.allow_tf32 = tf32
            a @ b
            torch.cuda.synchronize()
            best = float("inf")
            for _ in range(repeats):
                start = time.perf_counter()
                a @ b
                torch.cuda.synchronize()
                best = min(best, time.perf_counter() - start)
            rates[name] = 2 * size**3 / best / 1e12
    finally:
        torch.backends.cuda.matmul.allow_tf32 = previous
    return rates


def train_speed(dataset: str, device: str, steps: int, warmup: int, work: Path) -> dict[str, Any]:
    """Steps/s of the paper preset's training step on `device` (after `warmup` steps)."""

    # The CPU side gets every core it may use (the width rule would give the 512-wide net 2 threads).
    threads = available_cores() if device == "cpu" else 0
    config = merge(
        preset("paper"), {"algo": "irvs", "dataset": dataset, "device": device, "threads": threads}
    )
    trainer = Trainer(config, work / f"train-{device}")
    for _ in range(warmup):
        trainer.train_step()
    sync = torch.cuda.synchronize if trainer.device.type == "cuda" else (lambda: None)
    sync()
    start = time.perf_counter()
    for _ in range(steps):
        trainer.train_step()
    sync()
    seconds = time.perf_counter() - start
    return {
        "device": str(trainer.device.torch),
        "device_name": trainer.device.name,
        "precision": trainer.device.precision,
        "threads": trainer.threads,
        "steps": steps,
        "seconds": seconds,
        "steps_per_s": steps / seconds,
    }


def serve_speed(
    model_path: Path, device: str, sizes: list[tuple[int, int]], steps: int, rounds: int
) -> list[dict[str, Any]]:
    """Best time of a `steps`-step sampler call at each BxN on `device`, over `rounds` rounds."""
    sampler = Sampler(load_model(model_path, device=device))
    flops = sampler.flops_per_chain_step()
    assert flops is not None
    rng = np.random.default_rng(0)
    rows = []
    for batch, chains in sizes:
        obs = rng.standard_normal((batch, OBS_DIM)).astype(np.float32)
        spec = sampler.default_spec.replace(steps=steps, num_samples=chains)
        sampler.sample(obs, spec.replace(steps=2), seed=0)  # warm-up: buffers, kernels, engines
        best = float("inf")
        for _ in range(rounds):
            start = time.perf_counter()
            sampler.sample(obs, spec, seed=0)
            best = min(best, time.perf_counter() - start)
        work = batch * chains * (steps + 1) * flops
        rows.append({
            "device": sampler.model.device, "size": f"{batch}x{chains}", "steps": steps, "seconds": best,
            "actions_per_s": batch / best, "gflops": work / best / 1e9,
        })  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.gpu", description=__doc__.split("\n\n")[0])
    parser.add_argument("--train-steps", type=int, default=200, help="timed GPU training steps")
    parser.add_argument("--cpu-train-steps", type=int, default=2, help="timed CPU training steps (0: none)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed training steps first")
    parser.add_argument("--sizes", default=DEFAULT_SIZES, help="comma-separated BxN (states x chains)")
    parser.add_argument("--steps", type=int, default=100, help="Langevin steps per serving call")
    parser.add_argument("--rounds", type=int, default=3, help="timed serving calls per size on the GPU")
    parser.add_argument("--cpu-rounds", type=int, default=1, help="timed serving calls per size on the CPU")
    parser.add_argument("--json", type=Path, default=Path("bench/results/gpu.json"))
    args = parser.parse_args(argv)
    sizes = [tuple(int(x) for x in size.lower().split("x")) for size in args.sizes.split(",")]

    here = what_is_here()
    report: dict[str, Any] = {
        "command": " ".join(["python -m bench.gpu", *(sys.argv[1:] if argv is None else argv)]),
        "machine": machine(),
        "cpu_flags": cpu_flags(),
        "found": here,
        "gpu": here["torch_gpu"],
    }
    if here["torch_gpu"] is None and not here["onnxruntime_cuda"]:
        reason = (
            f"no GPU here: torch {here['torch']} finds no CUDA device and ONNX Runtime offers "
            f"{', '.join(here['onnxruntime_providers'])}; nothing measured"
        )
        print(reason)
        write_json(args.json, {**report, "reason": reason, "training": [], "serving": []})
        return 0

    with tempfile.TemporaryDirectory(prefix="irvs-bench-gpu-") as tmp:
        work = Path(tmp)
        training: list[dict[str, Any]] = []
        skipped: list[str] = []
        if here["torch_gpu"] is not None:
            report["gemm_tflops"] = gemm_tflops()
            report["datasheet_tflops"] = datasheet_peak(here["torch_gpu"])
            dataset = str(generate_didactic(str(work / "data"), episodes=200, seed=0, progress=False))
            training.append(train_speed(dataset, "cuda", args.train_steps, args.warmup, work))
            if args.cpu_train_steps:
                training.append(train_speed(dataset, "cpu", args.cpu_train_steps, 1, work))
        else:
            skipped.append("training: torch finds no CUDA device (a CPU build of torch?)")
        serving: list[dict[str, Any]] = []
        model_path = export_bench_model(work / "bench.onnx", 512, 8)
        if here["onnxruntime_cuda"]:
            serving += serve_speed(model_path, "cuda", sizes, args.steps, args.rounds)
            if args.cpu_rounds:
                serving += serve_speed(model_path, "cpu", sizes, args.steps, args.cpu_rounds)
        else:
            skipped.append("serving: ONNX Runtime has no CUDA provider (pip install 'irvs[gpu]')")
    peaks = {"measured": report.get("gemm_tflops"), "datasheet": report.get("datasheet_tflops")}
    for row in serving:
        for source, peak in peaks.items():
            for kind, tflops in (peak or {}).items():
                row[f"of_{source}_{kind}"] = row["gflops"] / 1e3 / tflops if row["device"] == "cuda" else None
    report.update(training=training, serving=serving, skipped=skipped)

    if training:
        print_table(
            ["device", "name", "precision", "steps", "steps/s"],
            [[r["device"], r["device_name"], r["precision"], r["steps"], r["steps_per_s"]] for r in training],
        )
    if serving:
        print_table(
            ["device", "BxN", "steps", "actions/s", "GFLOP/s", "of TF32 (measured)"],
            [
                [
                    r["device"],
                    r["size"],
                    r["steps"],
                    r["actions_per_s"],
                    r["gflops"],
                    r.get("of_measured_tf32"),
                ]
                for r in serving
            ],
        )
    for line in skipped:
        print(f"skipped {line}")
    write_json(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
