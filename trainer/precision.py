"""Training precision: fp32, or bf16 autocast (`torch.autocast("cpu", torch.bfloat16)`) on a CPU with bf16
instructions (AMX tiles or AVX512_BF16: `service.protocol.host.cpu_features`). On a CPU without them bf16 would be
emulated (slower than fp32, for no gain), so `--precision bf16` is refused there and `auto` stays fp32 and says
so. Master weights, the optimiser and the loss's reductions stay fp32 (autocast casts the matrix products only)."""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Literal

import torch

from service.protocol.host import cpu_features

TrainPrecision = Literal["fp32", "bf16"]
PRECISION_CHOICES = ("fp32", "bf16", "auto")


def resolve_precision(asked: str, cpuinfo: Path = Path("/proc/cpuinfo")) -> tuple[TrainPrecision, str]:
    """(precision to train at, why) for `--precision` fp32, bf16 or auto; ValueError in one sentence when bf16
    is asked of a CPU without bf16 instructions."""
    if asked not in PRECISION_CHOICES:
        raise ValueError(f"--precision must be one of {', '.join(PRECISION_CHOICES)}, got {asked!r}")
    if asked == "fp32":
        return "fp32", "fp32 as asked"
    features = cpu_features(cpuinfo)
    if features != "none":
        return (
            "bf16",
            f"bf16 autocast{' as asked' if asked == 'bf16' else ' (auto)'} on this CPU's {features}",
        )
    if asked == "bf16":
        raise ValueError(
            "--precision bf16 needs a CPU with bf16 instructions (amx_bf16 or avx512_bf16 in /proc/cpuinfo) and "
            "this one has neither; train with --precision fp32 (or auto)"
        )
    return "fp32", "auto: fp32, this CPU has no bf16 instructions (amx_bf16 or avx512_bf16)"


def autocast(precision: TrainPrecision) -> contextlib.AbstractContextManager:
    """The context a training step's forward and loss run in."""
    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()
