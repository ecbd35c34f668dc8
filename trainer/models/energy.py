"""The energy network E(s, y), y = (a, G) for IRvS or y = a for IBC, with its input gradient written by hand.

One definition serves training, the torch Langevin sampler, ONNX export and the tests:

    x0 = standardise(s) @ P_s^T + p_s                  (once per state)
    h  = x0[:, None, :] + y @ P_y^T                     (per chain, broadcast over the N chains)
    h  = h + W2 relu(W1 relu(h) + b1) + b2              (depth / 2 pre-activation residual blocks)
    E  = w_o . relu(h) + b_o

Spectral norm sits on every dense layer. `energy_and_grad` returns E and dE/dy by the chain rule through the
ReLU masks, in plain tensor ops: torch's ONNX exporter cannot export `autograd.grad`, and the same ops stay
differentiable with respect to the parameters, which the gradient penalty needs.
"""

from __future__ import annotations

import torch
from torch import nn

from trainer.models.layers import ObsStandardizer, dense


class EnergyNet(nn.Module):
    def __init__(self, obs_dim: int, y_dim: int, width: int, depth: int, spectral_norm: bool = True) -> None:
        super().__init__()
        if depth % 2:
            raise ValueError(f"depth must be even (residual blocks of two layers), got {depth}")
        self.obs_dim, self.y_dim, self.width, self.depth = obs_dim, y_dim, width, depth
        self.standardize = ObsStandardizer(obs_dim)
        self.proj_obs = dense(obs_dim, width, spectral_norm=spectral_norm)
        self.proj_y = dense(y_dim, width, bias=False, spectral_norm=spectral_norm)
        self.blocks = nn.ModuleList(
            nn.ModuleList(
                [
                    dense(width, width, spectral_norm=spectral_norm),
                    dense(width, width, spectral_norm=spectral_norm),
                ]
            )
            for _ in range(depth // 2)
        )
        self.head = dense(width, 1, spectral_norm=spectral_norm)

    def encode_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """[B, obs_dim] raw observations -> [B, width] projection, computed once per state."""
        return self.proj_obs(self.standardize(obs))

    def energy_and_grad(self, obs_feat: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs_feat [B, width], y [B, N, y_dim] -> energy [B, N], dE/dy [B, N, y_dim]."""
        h = obs_feat.unsqueeze(1) + torch.matmul(y, self.proj_y.weight.t())
        trace: list[tuple[torch.Tensor, torch.Tensor]] = []
        for first, second in self.blocks:
            t = torch.matmul(torch.relu(h), first.weight.t()) + first.bias
            trace.append((h, t))
            h = h + torch.matmul(torch.relu(t), second.weight.t()) + second.bias
        w_out = self.head.weight[0]
        energy = torch.matmul(torch.relu(h), w_out) + self.head.bias[0]

        grad_h = (h > 0).to(h.dtype) * w_out
        for (h_in, t), (first, second) in zip(reversed(trace), reversed(self.blocks), strict=True):
            grad_t = torch.matmul(grad_h, second.weight) * (t > 0).to(t.dtype)
            grad_h = grad_h + torch.matmul(grad_t, first.weight) * (h_in > 0).to(h_in.dtype)
        grad_y = torch.matmul(grad_h, self.proj_y.weight)
        return energy, grad_y

    def energy(self, obs_feat: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Energy alone, no input gradient: the autograd reference for the hand-written backward (tests, the export
        check) and energy landscapes for plots."""
        h = obs_feat.unsqueeze(1) + torch.matmul(y, self.proj_y.weight.t())
        for first, second in self.blocks:
            h = h + second(torch.relu(first(torch.relu(h))))
        return self.head(torch.relu(h)).squeeze(-1)

    def forward(self, obs: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw obs [B, obs_dim], y [B, N, y_dim] -> (energy [B, N], dE/dy [B, N, y_dim])."""
        return self.energy_and_grad(self.encode_obs(obs), y)
