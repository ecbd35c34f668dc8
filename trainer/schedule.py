"""The learning rate as a function of how much of the run's budget is spent.

A run's budget is either its step count (`optim.steps`) or, in the experiments, CPU seconds; the schedule reads
the fraction spent, so a method that takes many cheap steps and one that takes few costly ones both anneal over
the same budget. The paper's rule (x0.99 every 100 steps) is kept as "step": it depends on the step count alone,
so under a CPU-second budget the fastest method is annealed to nothing early (BC's lr is 7e-7 at 72k steps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

LR_SCHEDULES = ("step", "cosine", "constant")


def check_schedule(name: str) -> None:
    if name not in LR_SCHEDULES:
        raise ValueError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {name!r}")


@dataclass(frozen=True)
class LearningRateSchedule:
    # One of LR_SCHEDULES.
    kind: str
    # The learning rate at the start.
    lr: float
    # "step": multiply by `decay` every `decay_steps` steps.
    decay: float = 1.0
    decay_steps: int = 1

    def __post_init__(self) -> None:
        check_schedule(self.kind)

    def at(self, step: int, progress: float) -> float:
        """The learning rate of step `step` (0-based), `progress` in [0, 1] of the budget spent before it."""
        if self.kind == "step":
            return self.lr * self.decay ** (step // self.decay_steps)
        if self.kind == "cosine":
            # Half a cosine from lr to 0 over the budget.
            return self.lr * 0.5 * (1.0 + math.cos(math.pi * min(max(progress, 0.0), 1.0)))
        return self.lr
