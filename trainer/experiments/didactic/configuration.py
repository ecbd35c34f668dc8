"""The didactic experiment's configuration: the goals' names, the settings of Figure 2 and `DidacticConfig` (the
dataset, the training config from the cpu preset, the rollouts). Imports no torch."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from clients.envs.four_goal_room import GOAL_REWARDS, GOALS
from trainer.config import TrainConfig, merge, preset

GOAL_NAMES = [f"{r:+g} ({int(x):+d},{int(y):+d})" for r, (x, y) in zip(GOAL_REWARDS, GOALS, strict=True)]


@dataclass(frozen=True)
class DidacticSetting:
    """One evaluated setting of Figure 2."""

    # Exponential tilt.
    eta_inv: float
    # Chain selection rule (service.protocol.sampler): `sample` draws from p(a, G | s) itself (the eta_inv = 0
    # claim is about that distribution); `softmax` weighs the chains' final energies instead, shown beside it.
    select: str


@dataclass(frozen=True)
class DidacticConfig:
    # Episodes in the generated dataset.
    episodes: int = 2000
    # Seed of data, training and evaluation.
    seed: int = 0
    # Rollouts per setting (--quick: QUICK_ROLLOUTS).
    rollouts: int = 200
    # Changes to the training config below (e.g. {"optim": {"steps": 500}}), applied with `merge`.
    train_overrides: dict[str, Any] = field(default_factory=dict)
    settings: tuple[DidacticSetting, ...] = (
        DidacticSetting(0.0, "sample"),
        DidacticSetting(0.0, "softmax"),
        DidacticSetting(5.0, "argmin"),
    )

    def train_config(self, dataset: str) -> TrainConfig:
        """The cpu preset as `trainer fit` uses it (trainer/config.py says why each value is what it is), with the
        figure's cumulative return; a new object each call (the caller's config is never changed)."""
        base = merge(
            preset("cpu"),
            {
                "algo": "irvs",
                "dataset": dataset,
                "seed": self.seed,
                "threads": 1,
                "log_every": 25,
                "data": {"return_definition": "cumulative"},
            },
        )
        return merge(base, self.train_overrides) if self.train_overrides else base


# --quick: the same training run (reused when present), fewer rollouts; results beside the full ones.
QUICK_ROLLOUTS = 50
