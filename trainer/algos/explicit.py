"""Explicit baselines sharing the data pipeline.

BC:          min E ||a - f(s)||^2.
RvS:         a categorical p(G | s) over `num_atoms` atoms on the normalised return range (cross-entropy on the
             nearest atom) plus a return-conditioned policy f(s, G) (MSE). At inference
             G^ = argmax_G log p(G | s) + eta_inv * G (the exponential tilt; the paper uses eta_inv = 10) and
             a = f(s, G^).
RvS-target:  the same policy conditioned on a hand-set target return (config.rvs.target_return, raw units;
             default the dataset's best return).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from service.protocol.normalization import Normalization
from service.protocol.sampler import SamplerSpec
from trainer.algos.base import Algorithm, PolicyOutput
from trainer.config import TrainConfig
from trainer.models.layers import MLP, ObsStandardizer


class BCPolicy(Algorithm):
    name = "bc"

    def __init__(self, config: TrainConfig, obs_dim: int, act_dim: int) -> None:
        super().__init__()
        self.standardize = ObsStandardizer(obs_dim)
        self.policy = MLP(obs_dim, act_dim, config.network.width, max(1, config.network.depth))

    def standardizer(self) -> ObsStandardizer:
        return self.standardize

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.clamp(self.policy(self.standardize(obs)), -1.0, 1.0)

    def loss(
        self, obs: torch.Tensor, action: torch.Tensor, ret: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, float]]:
        loss = F.mse_loss(self.policy(self.standardize(obs)), action)
        return loss, {"loss": float(loss.detach()), "mse": float(loss.detach())}

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, spec: SamplerSpec, generator: torch.Generator | None = None
    ) -> PolicyOutput:
        return PolicyOutput(action=self.forward(obs))


class RvSPolicy(Algorithm):
    uses_return = True

    def __init__(self, config: TrainConfig, obs_dim: int, act_dim: int, normalization: Normalization) -> None:
        super().__init__()
        self.name = config.algo
        self.learned_return = config.algo == "rvs"
        cfg = config.rvs
        self.standardize = ObsStandardizer(obs_dim)
        self.policy = MLP(obs_dim + 1, act_dim, cfg.width, cfg.depth)
        self.return_head = MLP(obs_dim, cfg.num_atoms, cfg.width, cfg.depth) if self.learned_return else None
        self.register_buffer("atoms", torch.linspace(-1.0, 1.0, cfg.num_atoms))
        raw_target = normalization.return_high if cfg.target_return is None else cfg.target_return
        target = float(normalization.normalize_return(torch.tensor(raw_target, dtype=torch.float64).numpy()))
        self.register_buffer("target_return", torch.tensor(target))

    def standardizer(self) -> ObsStandardizer:
        return self.standardize

    def return_logits(self, obs: torch.Tensor) -> torch.Tensor:
        """log p(G | s) up to a constant, over the atoms [B, num_atoms] (rvs only)."""
        if self.return_head is None:
            raise ValueError("rvs-target has no learned return distribution")
        return self.return_head(self.standardize(obs))

    def choose_return(self, obs: torch.Tensor, eta_inv: float) -> torch.Tensor:
        """G^ [B]: argmax of the tilted log p(G | s) (rvs) or the hand-set target (rvs-target)."""
        if self.return_head is None:
            return self.target_return.expand(len(obs))
        log_p = torch.log_softmax(self.return_logits(obs), dim=1)
        return self.atoms[torch.argmax(log_p + eta_inv * self.atoms, dim=1)]

    def policy_action(self, obs: torch.Tensor, ret: torch.Tensor) -> torch.Tensor:
        x = torch.cat([self.standardize(obs), ret.reshape(-1, 1)], dim=1)
        return torch.clamp(self.policy(x), -1.0, 1.0)

    def loss(
        self, obs: torch.Tensor, action: torch.Tensor, ret: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, dict[str, float]]:
        x = torch.cat([self.standardize(obs), ret], dim=1)
        policy_loss = F.mse_loss(self.policy(x), action)
        metrics = {"policy_mse": float(policy_loss.detach())}
        loss = policy_loss
        if self.return_head is not None:
            nearest = torch.argmin((ret - self.atoms.unsqueeze(0)).abs(), dim=1)
            return_loss = F.cross_entropy(self.return_logits(obs), nearest)
            loss = loss + return_loss
            metrics["return_ce"] = float(return_loss.detach())
        metrics["loss"] = float(loss.detach())
        return loss, metrics

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, spec: SamplerSpec, generator: torch.Generator | None = None
    ) -> PolicyOutput:
        ret = self.choose_return(obs, spec.eta_inv)
        return PolicyOutput(action=self.policy_action(obs, ret), ret=ret)
