"""`trainer fit`: train one algorithm on one dataset into a run folder."""

from __future__ import annotations

import argparse
import contextlib
import json
from pathlib import Path
from typing import Any

from trainer.config import (
    ALGORITHMS,
    DEVICE_PATTERN,
    PLACEMENT_KEYS,
    PRESETS,
    TrainConfig,
    merge,
    preset,
    read_config_file,
)
from trainer.process_group import DIST_TIMEOUT_S
from trainer.run_folder import check_run_folder
from trainer.threads import THREADS_RULE


def _flat(raw: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in raw.items():
        if isinstance(value, dict):
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def presets_table() -> str:
    """Every config key with its value in each preset (`trainer fit --help`)."""
    columns = {name: _flat(preset(name).to_dict()) for name in PRESETS}
    keys = [k for k in columns[PRESETS[0]] if k not in ("algo", "dataset", *PLACEMENT_KEYS)]
    width = max(len(k) for k in keys)
    cells = {name: [json.dumps(columns[name][k]) for k in keys] for name in PRESETS}
    sizes = {name: max(len(name), *map(len, cells[name])) for name in PRESETS}
    lines = [f"  {'config key':<{width}}  " + "  ".join(f"{name:>{sizes[name]}}" for name in PRESETS)]
    for i, key in enumerate(keys):
        values = "  ".join(f"{cells[name][i]:>{sizes[name]}}" for name in PRESETS)
        lines.append(f"  {key:<{width}}  {values}")
    return "\n".join(lines)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "fit",
        help="train a policy on an offline dataset",
        description="Train an algorithm on an offline dataset. The run folder receives config.json (the "
        "resolved config), dataset.json, metrics.jsonl (one JSON line every log_every steps), checkpoint.pt "
        "(networks, optimiser, schedule, step and generator state: --resume continues exactly), summary.json "
        "and learning-curve.png (did it learn: see the README's 'Did it learn?').",
        epilog="presets (the base of every run; --config and the flags below override single keys):\n"
        + presets_table()
        + "\n\n--algo rvs sets inference.eta_inv 10 (the paper's tilt for RvS) unless the config sets it.\n"
        + f"threads 0 means: {THREADS_RULE}.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--algo", choices=ALGORITHMS, required=True, help="algorithm to train")
    parser.add_argument(
        "--dataset",
        required=True,
        help="Minari id in the local store, a Minari dataset folder, or a D4RL-style .hdf5 file",
    )
    parser.add_argument("--out", required=True, type=Path, help="run folder to write (must be new or empty)")
    parser.add_argument(
        "--config",
        type=Path,
        help="JSON file of config overrides (nested like config.json; unknown keys are refused)",
    )
    parser.add_argument(
        "--preset",
        choices=PRESETS,
        default="cpu",
        help="base hyper-parameters: 'cpu' (default, sized for a small CPU) or 'paper' (the appendix tables); "
        "the table below lists what each sets",
    )
    parser.add_argument("--steps", type=int, help="gradient steps (default: the preset's optim.steps)")
    parser.add_argument("--seed", type=int, help="seed (default: the preset's seed, 0)")
    parser.add_argument(
        "--threads", type=int, help="torch threads (default: the config's threads; 0 chooses, see below)"
    )
    parser.add_argument(
        "--device",
        type=_device,
        metavar="{auto,cpu,cuda,cuda:N}",
        help="where to train (default: the config's device, auto): auto takes a CUDA GPU when torch finds one "
        "and the CPU otherwise (the log says which and why); cuda trains on a GPU (under torchrun each process "
        "on its LOCAL_RANK GPU, NCCL between them) with bf16 autocast where the GPU supports it, and refuses "
        "on a machine without one",
    )
    run_folder = parser.add_mutually_exclusive_group()
    run_folder.add_argument(
        "--resume", action="store_true", help="continue the run in --out from its checkpoint"
    )
    run_folder.add_argument(
        "--force",
        action="store_true",
        help="start afresh in an --out that holds an earlier run (its run files are removed first)",
    )
    parser.add_argument(
        "--precision",
        choices=["fp32", "bf16", "auto"],
        default="fp32",
        help="fp32 (default), bf16 (torch.autocast on a CPU with amx_bf16 or avx512_bf16; refused elsewhere) or "
        "auto (bf16 where the CPU has it, else fp32); the log records the precision and steps/s",
    )
    parser.add_argument(
        "--dist-timeout-s",
        type=_positive_seconds,
        default=DIST_TIMEOUT_S,
        metavar="S",
        help="under torchrun: how long a process waits for the others at a collective before the run stops with "
        f"one sentence (default {DIST_TIMEOUT_S:g}; gloo's own is 30 minutes)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def _positive_seconds(value: str) -> float:
    try:
        seconds = float(value)
    except ValueError:
        seconds = float("nan")
    if not seconds > 0:
        raise argparse.ArgumentTypeError(f"give a number of seconds above 0, got {value!r}")
    return seconds


def _device(value: str) -> str:
    if not DEVICE_PATTERN.fullmatch(value):
        raise argparse.ArgumentTypeError(f"choose auto, cpu, cuda or cuda:N, got {value!r}")
    return value


def resolve_config(args: argparse.Namespace) -> TrainConfig:
    config = preset(args.preset)
    # `merge` moves the tilt to the algorithm's default (RvS: 10; trainer.config.default_eta_inv).
    config = merge(config, {"algo": args.algo, "dataset": args.dataset})
    if args.config is not None:
        config = merge(config, read_config_file(args.config))
    cli: dict = {}
    if args.steps is not None:
        cli["optim"] = {"steps": args.steps}
    if args.seed is not None:
        cli["seed"] = args.seed
    if getattr(args, "threads", None) is not None:
        cli["threads"] = args.threads
    if getattr(args, "device", None) is not None:
        cli["device"] = args.device
    cli["algo"], cli["dataset"] = args.algo, args.dataset
    return merge(config, cli)


def run(args: argparse.Namespace) -> int:
    # torch (and the environments) only once the command runs: `trainer --help` builds every parser.
    from trainer.fit import DistributedContext, fit, run_device
    from trainer.precision import resolve_precision
    from trainer.summary import CURVE_FILE

    config = resolve_config(args)
    check_run_folder(args.out, resume=args.resume, force=args.force)  # before anything loads or logs

    device = run_device(config, DistributedContext.from_env())  # a device this machine lacks: one sentence
    if device.type == "cpu":
        resolve_precision(args.precision)  # bf16 on a CPU without it: one sentence, no run folder
    created = not args.out.exists()
    try:
        trainer = fit(
            config,
            args.out,
            resume=args.resume,
            progress=not args.quiet,
            precision=args.precision,
            dist_timeout_s=args.dist_timeout_s,
        )
    except BaseException:
        # A run that failed before writing anything (an unreadable dataset, Ctrl-C at once) leaves no empty
        # folder behind: the next try would find --out as it was.
        if created and args.out.is_dir() and not any(args.out.iterdir()):
            with contextlib.suppress(OSError):  # another rank (torchrun) removed it first
                args.out.rmdir()
        raise
    if trainer.summary is not None:  # under torchrun, rank 0 alone
        # The first summary line ("trained ... into RUN") is fit()'s log line; the learning check follows.
        for line in trainer.summary.lines()[1:]:
            print(line.strip())
        print(f"learning curve: {args.out / CURVE_FILE}")
    return 0
