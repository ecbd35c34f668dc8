"""What the machine offers, read one way by the service (session threads, precision choice) and the trainer
(torch threads, bf16 training): the CPUs this process may use and the CPU's matrix-unit flags. Standard library
only."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

CpuFeatures = Literal["amx", "avx512_bf16", "none"]


def available_cores(cgroup_root: Path = Path("/sys/fs/cgroup")) -> int:
    """CPUs this process may use: its affinity mask (which taskset and cpusets narrow), capped by a cgroup CPU
    quota (`docker run --cpus`, a Kubernetes CPU limit), which the mask does not show. A fractional quota
    rounds down: a thread past the quota would be throttled at the end of every period."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    quota = cgroup_cpu_quota(cgroup_root)
    if quota is not None:
        cores = min(cores, int(quota))
    return max(1, cores)


def cgroup_cpu_quota(root: Path) -> float | None:
    """The CPU quota in cores from cgroup v2 (`cpu.max`) or v1 (`cpu/cpu.cfs_quota_us`); None when unlimited or
    unreadable."""
    try:
        quota, period = (root / "cpu.max").read_text().split()[:2]
        return None if quota == "max" else int(quota) / int(period)
    except (OSError, ValueError):
        pass
    try:
        quota_us = int((root / "cpu" / "cpu.cfs_quota_us").read_text())
        period_us = int((root / "cpu" / "cpu.cfs_period_us").read_text())
    except (OSError, ValueError):
        return None
    return quota_us / period_us if quota_us > 0 and period_us > 0 else None


def cpu_features(cpuinfo: Path = Path("/proc/cpuinfo")) -> CpuFeatures:
    """What the CPU offers for bf16: AMX tiles (amx_bf16), AVX512 bf16 dot products, or neither."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return "none"
    flags: set[str] = set()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[1].split())
            break
    if "amx_bf16" in flags and "amx_tile" in flags:
        return "amx"
    if "avx512_bf16" in flags:
        return "avx512_bf16"
    return "none"


def has_int8_dot(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """Whether the CPU has int8 dot-product instructions (VNNI or AMX int8)."""
    try:
        text = cpuinfo.read_text()
    except OSError:
        return False
    for line in text.splitlines():
        if line.startswith("flags"):
            return bool(set(line.split(":", 1)[1].split()) & {"avx512_vnni", "avx_vnni", "amx_int8"})
    return False
