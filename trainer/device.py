"""Where a training run computes: `--device auto|cpu|cuda|cuda:N` resolved to one torch device, its name, the
autocast precision it trains at, and a sentence saying why.

Randomness stays on the CPU: batch indices, initial chains and Langevin noise are drawn from the run's CPU
generator and then moved (`to_device`), so a CPU run draws exactly what it drew before devices existed and a
GPU run of the same seed draws the same numbers (its arithmetic, bf16 autocast included, differs).
"""

from __future__ import annotations

import contextlib
import platform
import re
from dataclasses import dataclass
from pathlib import Path

import torch

# What --device accepts (checked by TrainConfig without torch: trainer.config.DEVICE_PATTERN).
DEVICE_CHOICES = ("auto", "cpu", "cuda", "cuda:N")


class DeviceUnavailable(ValueError):
    """The device asked for is not on this machine; the message is one sentence saying what to do."""


@dataclass(frozen=True)
class Device:
    torch: torch.device
    # Human name: the GPU's (torch.cuda.get_device_name) or the CPU's model name.
    name: str
    # One sentence: what was asked and why this device.
    why: str
    # bf16 autocast where the device runs it natively (CUDA with bf16 support); None: plain fp32.
    autocast: torch.dtype | None = None

    @property
    def type(self) -> str:
        return self.torch.type

    @property
    def precision(self) -> str:
        return "bf16 autocast" if self.autocast is not None else "fp32"

    def autocast_context(self) -> contextlib.AbstractContextManager:
        """Mixed precision for a training step's forward pass (a no-op context on fp32 devices)."""
        if self.autocast is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.type, dtype=self.autocast)


def cpu_name(cpuinfo: Path = Path("/proc/cpuinfo")) -> str:
    """The CPU's model name from /proc/cpuinfo (platform's guess elsewhere)."""
    try:
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "CPU"


def resolve_device(requested: str, *, local_rank: int | None = None) -> Device:
    """The device for `requested` (auto, cpu, cuda, cuda:N). `local_rank` (torchrun's LOCAL_RANK) picks the GPU
    of a rank for `cuda`. Raises DeviceUnavailable for a CUDA request on a machine without a usable GPU."""
    if requested == "cpu":
        return Device(torch.device("cpu"), cpu_name(), "cpu as asked")
    if requested == "auto":
        if not torch.cuda.is_available():
            return Device(
                torch.device("cpu"), cpu_name(), f"auto: no CUDA GPU is available ({_no_cuda_reason()}): cpu"
            )
        return _cuda(local_rank or 0, "auto: a CUDA GPU is available")
    match = re.fullmatch(r"cuda(?::(\d+))?", requested)
    if match is None:
        raise ValueError(f"--device must be one of {', '.join(DEVICE_CHOICES)}, got {requested!r}")
    if not torch.cuda.is_available():
        raise DeviceUnavailable(
            f"--device {requested} needs a CUDA GPU, but {_no_cuda_reason()}; use --device cpu or auto"
        )
    index = int(match.group(1)) if match.group(1) is not None else (local_rank or 0)
    count = torch.cuda.device_count()
    if index >= count:
        raise DeviceUnavailable(
            f"--device {requested} names GPU {index}, but this machine has {count} (cuda:0 to cuda:{count - 1})"
        )
    return _cuda(index, f"{requested} as asked")


def _cuda(index: int, why: str) -> Device:
    device = torch.device("cuda", index)
    autocast = torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    return Device(device, torch.cuda.get_device_name(index), why, autocast)


def _no_cuda_reason() -> str:
    if torch.version.cuda is None:
        return f"this torch ({torch.__version__}) is a CPU-only build"
    return f"torch {torch.__version__} (CUDA {torch.version.cuda}) finds no GPU"


def to_device(tensor: torch.Tensor, device: torch.device) -> torch.Tensor:
    """`tensor` (drawn on the CPU) on `device`: itself on the CPU; on a GPU through pinned memory, so the copy
    does not wait for the kernels already queued."""
    if device.type == "cpu":
        return tensor
    return tensor.pin_memory().to(device, non_blocking=True)
