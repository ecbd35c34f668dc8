"""Torch-eager robots of `python -m bench.fleet`: the trainer's own sampler (`trainer.langevin`, through
`trainer.evaluate.TorchPolicy`) in each robot's process, on one thread, as a user without the service would run
it. The net has the served model's size and random weights (speed does not depend on them); it has no warm
starts, so its warm rows run the warm setting's steps from uniform chains (the same arithmetic per action)."""

from __future__ import annotations

from typing import Any

import torch

from bench.common import build_policy
from trainer.evaluate import TorchPolicy


def torch_policy(net: dict[str, Any]) -> TorchPolicy:
    """`net`: width, depth, spectral_norm, obs_dim, act_dim, steps, num_samples (the card's)."""
    torch.set_num_threads(1)
    trained = build_policy(
        net["width"],
        net["depth"],
        steps=net["steps"],
        num_samples=net["num_samples"],
        obs_dim=net["obs_dim"],
        act_dim=net["act_dim"],
        spectral_norm=net["spectral_norm"],
    )
    return TorchPolicy(trained)
