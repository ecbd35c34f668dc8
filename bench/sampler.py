"""Sampler benchmark: the service's numpy + ONNX Runtime sampler against a plain torch-eager autograd reference,
on the same weights, beside the machine's fp32 GEMM roofline measured in the same run.

    python -m bench.sampler --threads 2 --json bench/results/sampler.json

Each size B x N (states x chains) runs the full K-step tilted Langevin chain and the selection; the time is the
best of the rounds in which torch and the service, each in a process of its own, take turns (the machine is
shared: the minimum is the least disturbed run, and taking turns puts a drift in load on both). There are at
least --repeats rounds, and more for quick sizes (up to --min-seconds of run time each). FLOPs count the forward and
input-backward of the energy net for every chain and step (4 * width^2 * depth per chain-step plus the small
projections), as `Sampler.flops_per_chain_step`.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import ACT_DIM, OBS_DIM, build_policy, gemm_roofline, machine, print_table, write_json
from service.model import load_model
from service.sampler import Sampler

DEFAULT_SIZES = "1x16,1x64,16x64,64x64"
TARGET_SPEEDUP = {"1x16": 2.0, "1x64": 1.5, "64x64": 1.15}
TARGET_ROOFLINE = {"16x64": 0.85, "64x64": 0.85}


def torch_eager_sampler(net, spec, has_return: bool):
    """The textbook way: autograd through the energy at every step (no hand-written gradient, no export)."""
    # torch only in the torch contender's process: the service contender's process imports this module too.
    import torch

    low, high = spec.box
    sizes = [float(a) for a in spec.step_sizes()]

    def run(obs: torch.Tensor, init: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        with torch.no_grad():
            feat = net.encode_obs(obs)
        y = init.clone()
        for alpha in sizes:
            y.requires_grad_(True)
            energy = net.energy(feat, y)
            if has_return:
                energy = energy - spec.eta_inv * y[..., -1]
            (grad,) = torch.autograd.grad(energy.sum(), y)
            with torch.no_grad():
                noise = torch.randn(y.shape, generator=generator)
                u = torch.clamp(0.5 * grad + spec.noise_scale * noise, -spec.delta_clip, spec.delta_clip)
                y = torch.clamp(y - alpha * u, low, high)
        with torch.no_grad():
            energy = net.energy(feat, y)
            score = energy - spec.eta_inv * y[..., -1] if has_return else energy
            index = torch.argmin(score, dim=1)
            return y[torch.arange(len(y)), index]

    return run


class Contender:
    """One sampler in a process of its own, timing a size on request. Each contender gets the machine to itself
    while it runs: the other waits on its pipe, so neither one's idle worker threads (torch's OpenMP pool, ONNX
    Runtime's spinning intra-op threads) take cores from the other."""

    def __init__(self, target, *args) -> None:
        context = mp.get_context("spawn")
        self.conn, child = context.Pipe()
        self.proc = context.Process(target=target, args=(child, *args), daemon=True)
        self.proc.start()
        child.close()

    def time(self, batch: int, chains: int, steps: int) -> float:
        self.conn.send((batch, chains, steps))
        answer = self.conn.recv()
        if isinstance(answer, str):
            raise RuntimeError(answer)
        return answer

    def close(self) -> None:
        self.conn.send(None)
        self.proc.join(30)


def _serve(conn, make_runner) -> None:
    """The worker loop: (batch, chains, steps) in, seconds of one full sampler call out."""
    try:
        run = make_runner()
        rng = np.random.default_rng(0)
        while (job := conn.recv()) is not None:
            batch, chains, steps = job
            obs = rng.standard_normal((batch, OBS_DIM)).astype(np.float32)
            start = time.perf_counter()
            run(obs, chains, steps)
            conn.send(time.perf_counter() - start)
    except Exception as exc:  # the parent reports it; a worker must not hang the benchmark
        conn.send(f"{type(exc).__name__}: {exc}")


def _torch_worker(conn, net_path: str, spec, threads: int) -> None:
    def make():
        # torch only in this contender's process (see torch_eager_sampler).
        import torch

        torch.set_num_threads(threads)
        net = torch.load(net_path, weights_only=False)
        samplers: dict[int, object] = {}
        generator = torch.Generator().manual_seed(0)

        def run(obs: np.ndarray, chains: int, steps: int) -> None:
            if steps not in samplers:
                samplers[steps] = torch_eager_sampler(net, spec.replace(steps=steps), has_return=True)
            init = torch.rand(len(obs), chains, ACT_DIM + 1, generator=generator) * 2.1 - 1.05
            samplers[steps](torch.from_numpy(obs), init, generator)

        return run

    _serve(conn, make)


def _service_worker(conn, model_path: str, spec, threads: int) -> None:
    def make():
        sampler = Sampler(load_model(model_path, threads=threads))

        def run(obs: np.ndarray, chains: int, steps: int) -> None:
            sampler.sample(obs, spec.replace(num_samples=chains, steps=steps), seed=0)

        return run

    _serve(conn, make)


def best_times(
    contenders: dict[str, Contender], batch: int, chains: int, steps: int, repeats: int, min_seconds: float
) -> tuple[dict[str, float], int]:
    """Best time of each contender over rounds in which they take turns (a drift in the machine's load falls on
    all of them alike), and the number of rounds: at least `repeats`, and more for quick sizes until each
    contender has run for about `min_seconds` (20 rounds at most), so a short call gets as many chances at a
    quiet moment as a long one. A 2-step call on the same shapes warms each up first."""
    for contender in contenders.values():
        contender.time(batch, chains, 2)
    best = dict.fromkeys(contenders, float("inf"))
    rounds, total = 0, dict.fromkeys(contenders, 0.0)
    while rounds < repeats or (rounds < 20 and min(total.values()) < min_seconds):
        for name, contender in contenders.items():
            elapsed = contender.time(batch, chains, steps)
            best[name] = min(best[name], elapsed)
            total[name] += elapsed
        rounds += 1
    return best, rounds


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m bench.sampler", description=__doc__.split("\n\n")[0])
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--depth", type=int, default=8)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--sizes", default=DEFAULT_SIZES, help="comma-separated BxN (states x chains)")
    parser.add_argument("--threads", type=int, default=2, help="threads for torch and ONNX Runtime alike")
    parser.add_argument("--repeats", type=int, default=3, help="rounds per size at least")
    parser.add_argument(
        "--min-seconds",
        type=float,
        default=3.0,
        help="more rounds for quick sizes, up to this much run time each",
    )
    parser.add_argument(
        "--gemm",
        default="4096x2048x2048",
        help="MxKxN of the fp32 GEMM that measures the roofline (default 4096x2048x2048)",
    )
    parser.add_argument("--json", type=Path, default=Path("bench/results/sampler.json"))
    return parser


def _export(args: argparse.Namespace, folder: Path) -> tuple[Path, Path, Any, float]:
    """The benchmark's net in `folder`: exported for the service and saved (spectral norm folded) for torch; with
    the sampler settings both run and the FLOPs of one chain-step."""
    # torch only here and in the torch worker: the service contender's process imports this module too.
    import torch

    from trainer.export import export_policy
    from trainer.models.layers import fold_spectral_norm

    torch.set_num_threads(1)  # this process only builds and exports; the contenders run in their own
    policy = build_policy(args.width, args.depth, steps=args.steps)
    model_path = export_policy(policy, folder / "bench.onnx")
    net_path = folder / "net.pt"
    torch.save(fold_spectral_norm(policy.algorithm.net), net_path)
    sampler = Sampler(load_model(model_path, threads=1))
    spec = sampler.default_spec.replace(steps=args.steps)
    flops_chain_step = sampler.flops_per_chain_step()
    assert flops_chain_step is not None
    assert sampler.y_dim == ACT_DIM + 1
    return model_path, net_path, spec, flops_chain_step


def _measure(
    contenders: dict[str, Contender], args: argparse.Namespace, flops_chain_step: float
) -> list[dict]:
    """Every size's best time of each contender, as actions per second and GFLOP/s."""
    results = []
    for size in args.sizes.split(","):
        batch, chains = (int(x) for x in size.lower().split("x"))
        flops = flops_chain_step * batch * chains * args.steps
        best, rounds = best_times(contenders, batch, chains, args.steps, args.repeats, args.min_seconds)
        t_torch, t_service = best["torch"], best["service"]
        result = {
            "size": size, "states": batch, "chains": chains, "steps": args.steps,
            "torch_eager_s": t_torch, "service_s": t_service,
            "torch_eager_actions_per_s": batch / t_torch, "service_actions_per_s": batch / t_service,
            "torch_eager_gflops": flops / t_torch / 1e9, "service_gflops": flops / t_service / 1e9,
            "speedup": t_torch / t_service, "rounds": rounds,
        }  # fmt: skip
        results.append(result)
        print(f"{size}: torch eager {t_torch * 1e3:.1f} ms, service {t_service * 1e3:.1f} ms (best of {rounds})",
              flush=True)  # fmt: skip
    return results


def _score(results: list[dict], roofline: float) -> list[list]:
    """Each result against its targets (speed-up over torch, fraction of the roofline); the table's rows."""
    rows = []
    for r in results:
        r["service_fraction_of_roofline"] = r["service_gflops"] / roofline
        r["speedup_target"] = TARGET_SPEEDUP.get(r["size"])
        r["roofline_target"] = TARGET_ROOFLINE.get(r["size"])
        met = []
        if r["speedup_target"]:
            met.append(
                f"{'met' if r['speedup'] >= r['speedup_target'] else 'MISSED'} >={r['speedup_target']}x"
            )
        if r["roofline_target"]:
            ok = r["service_fraction_of_roofline"] >= r["roofline_target"]
            met.append(f"{'met' if ok else 'MISSED'} >={r['roofline_target']:.0%} roof")
        rows.append([
            r["size"], r["torch_eager_actions_per_s"], r["service_actions_per_s"], r["torch_eager_gflops"],
            r["service_gflops"], f"{r['service_fraction_of_roofline']:.0%}", f"{r['speedup']:.2f}x",
            ", ".join(met),
        ])  # fmt: skip
    return rows


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    m, k, n = (int(x) for x in args.gemm.lower().split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="irvs-bench-"))
    model_path, net_path, spec, flops_chain_step = _export(args, tmp)

    roof_start = gemm_roofline(args.threads, m, k, n)
    print(
        f"fp32 GEMM {m}x{k}x{n}: numpy {roof_start['numpy']:.0f}, onnxruntime "
        f"{roof_start['onnxruntime']:.0f} GFLOP/s"
    )
    contenders = {
        "torch": Contender(_torch_worker, str(net_path), spec, args.threads),
        "service": Contender(_service_worker, str(model_path), spec, args.threads),
    }
    results = _measure(contenders, args, flops_chain_step)
    for contender in contenders.values():
        contender.close()
    shutil.rmtree(tmp, ignore_errors=True)
    roof_end = gemm_roofline(args.threads, m, k, n)
    roofline = max(*roof_start.values(), *roof_end.values())
    rows = _score(results, roofline)
    print(
        f"\n{args.width}x{args.depth} energy net, {args.steps} steps, {args.threads} threads; "
        f"roofline {roofline:.0f} GFLOP/s (best fp32 GEMM of numpy / ONNX Runtime in this run)"
    )
    print_table(
        [
            "BxN",
            "torch act/s",
            "service act/s",
            "torch GFLOP/s",
            "service GFLOP/s",
            "of roof",
            "speedup",
            "targets",
        ],
        rows,
    )
    write_json(
        args.json,
        {
            "benchmark": "sampler",
            "command": "python -m bench.sampler " + " ".join(argv if argv is not None else sys.argv[1:]),
            "net": {"width": args.width, "depth": args.depth, "obs_dim": OBS_DIM, "act_dim": ACT_DIM},
            "threads": args.threads,
            "flops_per_chain_step": flops_chain_step,
            "roofline_gflops": roofline,
            "gemm_shape": [m, k, n],
            "gemm_start": roof_start,
            "gemm_end": roof_end,
            "machine": machine() | {"load_avg": os.getloadavg()},
            "results": results,
        },
    )  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
