"""Sampler benchmark: the service's numpy + ONNX Runtime sampler against a plain torch-eager autograd reference,
on the same weights, beside the machine's fp32 GEMM roofline measured in the same run.

    python -m bench.sampler --threads 2 --json bench/results/sampler.json

Each size B x N (states x chains) runs the full K-step tilted Langevin chain and the selection; the time is the
best of --repeats rounds in which torch and the service take turns (the machine is shared: the minimum is the
least disturbed run, and taking turns puts a drift in load on both). FLOPs count the forward and
input-backward of the energy net for every chain and step (4 * width^2 * depth per chain-step plus the small
projections), as `Sampler.flops_per_chain_step`.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import build_policy, gemm_roofline, machine, print_table, write_json

DEFAULT_SIZES = "1x16,1x64,16x64,64x64"
TARGET_SPEEDUP = {"1x16": 2.0, "1x64": 1.5, "64x64": 1.15}
TARGET_ROOFLINE = {"16x64": 0.85, "64x64": 0.85}


def torch_eager_sampler(net, spec, has_return: bool):
    """The textbook way: autograd through the energy at every step (no hand-written gradient, no export)."""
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


def best_times(fns: dict, repeats: int, warmups: dict) -> dict[str, float]:
    """Best time of each function over `repeats` rounds, the functions taking turns within a round, so a drift in
    the machine's load falls on all of them alike."""
    for name in fns:
        warmups[name]()  # buffers, kernels, allocator
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.sampler", description=__doc__.split("\n\n")[0])
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--depth", type=int, default=8)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--sizes", default=DEFAULT_SIZES, help="comma-separated BxN (states x chains)")
    parser.add_argument("--threads", type=int, default=2, help="threads for torch and ONNX Runtime alike")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", type=Path, default=Path("bench/results/sampler.json"))
    args = parser.parse_args(argv)

    import torch

    from service.model import load_model
    from service.sampler import Sampler
    from trainer.export import export_policy
    from trainer.models.layers import fold_spectral_norm

    torch.set_num_threads(args.threads)
    policy = build_policy(args.width, args.depth, steps=args.steps)
    with tempfile.TemporaryDirectory() as tmp:
        path = export_policy(policy, Path(tmp) / "bench.onnx")
        sampler = Sampler(load_model(path, threads=args.threads))
    spec = sampler.default_spec.replace(steps=args.steps)
    net = fold_spectral_norm(policy.algorithm.net)
    eager = torch_eager_sampler(net, spec, has_return=True)
    eager_short = torch_eager_sampler(net, spec.replace(steps=2), has_return=True)
    flops_chain_step = sampler.flops_per_chain_step()
    assert flops_chain_step is not None

    roof_start = gemm_roofline(args.threads)
    print(
        f"fp32 GEMM 4096x2048x2048: numpy {roof_start['numpy']:.0f}, onnxruntime "
        f"{roof_start['onnxruntime']:.0f} GFLOP/s"
    )
    rows, results = [], []
    rng = np.random.default_rng(0)
    for size in args.sizes.split(","):
        batch, chains = (int(x) for x in size.lower().split("x"))
        obs = rng.standard_normal((batch, policy.dataset.obs_dim)).astype(np.float32)
        case = spec.replace(num_samples=chains)
        flops = flops_chain_step * batch * chains * args.steps
        obs_t = torch.from_numpy(obs)
        init = torch.rand(batch, chains, sampler.y_dim) * 2.1 - 1.05
        gen = torch.Generator().manual_seed(0)
        short = case.replace(steps=2)  # warm-up on the same shapes, without paying a full chain
        best = best_times(
            {
                "torch": lambda obs_t=obs_t, init=init, gen=gen: eager(obs_t, init, gen),
                "service": lambda obs=obs, case=case: sampler.sample(obs, case, seed=0),
            },
            args.repeats,
            {
                "torch": lambda obs_t=obs_t, init=init, gen=gen: eager_short(obs_t, init, gen),
                "service": lambda obs=obs, short=short: sampler.sample(obs, short, seed=0),
            },
        )
        t_torch, t_service = best["torch"], best["service"]
        result = {
            "size": size, "states": batch, "chains": chains, "steps": args.steps,
            "torch_eager_s": t_torch, "service_s": t_service,
            "torch_eager_actions_per_s": batch / t_torch, "service_actions_per_s": batch / t_service,
            "torch_eager_gflops": flops / t_torch / 1e9, "service_gflops": flops / t_service / 1e9,
            "speedup": t_torch / t_service,
        }  # fmt: skip
        results.append(result)
        print(f"{size}: torch eager {t_torch * 1e3:.1f} ms, service {t_service * 1e3:.1f} ms", flush=True)
    roof_end = gemm_roofline(args.threads)
    roofline = max(*roof_start.values(), *roof_end.values())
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
            "command": "python -m bench.sampler " + " ".join(argv if argv is not None else __import__("sys").argv[1:]),
            "net": {"width": args.width, "depth": args.depth, "obs_dim": policy.dataset.obs_dim,
                    "act_dim": policy.dataset.act_dim},
            "threads": args.threads,
            "flops_per_chain_step": flops_chain_step,
            "roofline_gflops": roofline,
            "gemm_start": roof_start,
            "gemm_end": roof_end,
            "machine": machine() | {"load_avg": __import__("os").getloadavg()},
            "results": results,
        },
    )  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
