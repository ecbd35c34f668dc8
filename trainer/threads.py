"""How many torch threads a training run uses when its config says `threads: 0` (torch-free).

Training steps are [batch x chains, width] GEMMs. Measured here (docs/training-threads.md) on the cpu preset's
256-wide net, a second thread gains little on an idle 2-core machine and loses several-fold when the cores are
shared, so the default gives one thread per 256 units of width, capped by the CPUs this process may use
(`service.protocol.host.available_cores`: the affinity mask, capped by a cgroup CPU quota such as docker --cpus).
"""

from __future__ import annotations

from typing import Any

from service.protocol.host import available_cores

# One thread per this many units of network width.
WIDTH_PER_THREAD = 256

THREADS_RULE = (
    f"one torch thread per {WIDTH_PER_THREAD} units of network width (at least 1), at most the CPUs this "
    "process may use (affinity mask capped by a cgroup CPU quota)"
)


def net_width(config: Any) -> int:
    """The width of the networks a TrainConfig trains (RvS's own for rvs and rvs-target)."""
    return config.rvs.width if config.algo in ("rvs", "rvs-target") else config.network.width


def default_threads(width: int, cores: int | None = None) -> int:
    """Torch threads for a net `width` wide on `cores` usable CPUs (default: `available_cores()`)."""
    if cores is None:
        cores = available_cores()
    return max(1, min(cores, width // WIDTH_PER_THREAD))


def threads_for(config_threads: int, width: int, processes: int = 1) -> tuple[int, str]:
    """(threads, why) for one of `processes` training processes (torchrun) on this machine: the config's positive
    value, or the default rule's choice for 0 (the usable CPUs shared out between the processes)."""
    if config_threads > 0:
        return config_threads, "threads set by the config"
    cores = available_cores()
    share = max(1, cores // max(1, processes))
    where = f"{cores} usable CPU(s)" + (f" shared by {processes} processes" if processes > 1 else "")
    return default_threads(width, share), f"the default for width {width} on {where}"


def use_default_threads(config: Any) -> int:
    """Set torch's thread count for running (not training) a run's networks by the same rule; returns it."""
    # torch only here: the command line reads this module's defaults while it parses.
    import torch

    threads, _ = threads_for(config.threads, net_width(config))
    torch.set_num_threads(threads)
    return threads
