"""What every algorithm provides: a loss on a batch, and actions for raw observations."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from service.protocol.sampler import SamplerSpec
from trainer.models.layers import ObsStandardizer


@dataclass
class PolicyOutput:
    """Actions chosen for a batch of states, in the normalised space."""

    action: torch.Tensor  # [B, act_dim] in [-1, 1] (EBMs: the box [-1 - b, 1 + b])
    ret: torch.Tensor | None = None  # [B] predicted (or targeted) normalised return, where the model has one
    energy: torch.Tensor | None = None  # [B] energy of the chosen chain, for energy models


class Algorithm(nn.Module):
    """Base class: subclasses set `name`, build their networks and implement `loss` and `act`."""

    name: str = ""
    # Energy models sample with Langevin; explicit ones run a forward pass.
    is_energy_model: bool = False
    # Whether the model predicts or conditions on a return.
    uses_return: bool = False

    def loss(
        self, obs: torch.Tensor, action: torch.Tensor, ret: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """obs raw [B, obs_dim], action [B, act_dim] and ret [B, 1] normalised -> (loss, metrics)."""
        raise NotImplementedError

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, spec: SamplerSpec, generator: torch.Generator | None = None
    ) -> PolicyOutput:
        """Raw observations [B, obs_dim] -> normalised actions (and return and energy where the model has them)."""
        raise NotImplementedError

    def standardizer(self) -> ObsStandardizer:
        raise NotImplementedError
