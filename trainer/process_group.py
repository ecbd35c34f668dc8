"""The torchrun side of a fit that the command line and `trainer.fit` share, torch-free: how long a rank waits for
the others at a collective, and the error it ends with when they do not come.

gloo's own default wait is 30 minutes: a rank held back (stalled in its data loading, stopped, or stuck in a
native call) left the others waiting that long at their next collective, and the job looked hung.
"""

from __future__ import annotations

# Seconds a rank waits for the others at a collective (the DDP gradient average, a barrier, a checkpoint's gather)
# before the run stops with RanksLost; generous for a machine under load, short of looking hung.
DIST_TIMEOUT_S = 300.0


class RanksLost(RuntimeError):
    """A collective of a torchrun job timed out or lost a peer: one sentence for the user (exit 1)."""

    def __init__(self, rank: int, world_size: int, timeout_s: float, step: int, reason: str) -> None:
        super().__init__(
            f"rank {rank} of {world_size} waited for the other ranks at step {step} and they did not answer within "
            f"{timeout_s:g} s or one left ({reason}); the run stopped: torchrun's log tells what happened to the "
            "others, --resume continues from the last checkpoint, --dist-timeout-s sets the wait"
        )
