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

    def _trunk(
        self, obs_feat: torch.Tensor, y: torch.Tensor
    ) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
        """The residual trunk: relu(h) after the last block [B, N, width], and each block's (relu(h_in), relu(t)),
        the activations the hand-written backward masks with."""
        h = obs_feat.unsqueeze(1) + torch.matmul(y, self.proj_y.weight.t())
        trace: list[tuple[torch.Tensor, torch.Tensor]] = []
        for first, second in self.blocks:
            relu_h = torch.relu(h)
            relu_t = torch.relu(torch.matmul(relu_h, first.weight.t()) + first.bias)
            trace.append((relu_h, relu_t))
            h = h + torch.matmul(relu_t, second.weight.t()) + second.bias
        return torch.relu(h), trace

    def _head(self, relu_h: torch.Tensor, w_out: torch.Tensor) -> torch.Tensor:
        return torch.matmul(relu_h, w_out) + self.head.bias[0]

    def energy_and_grad(self, obs_feat: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs_feat [B, width], y [B, N, y_dim] -> energy [B, N], dE/dy [B, N, y_dim]."""
        # Each weight is read as often as before the split (a spectral-norm weight read in training mode outside
        # parametrize.cached() runs a power iteration).
        relu_h, trace = self._trunk(obs_feat, y)
        w_out = self.head.weight[0]
        return self._head(relu_h, w_out), self._input_grad(relu_h, trace, w_out)

    def trunk_energy(self, obs_feat: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The first output of `energy_and_grad`, bit for bit, without the input gradient (a Langevin chain's
        last evaluation needs only the energy). It reads each weight once where `energy_and_grad` reads the
        trunk's twice: the same values only where spectral norm does not iterate (eval mode, cached weights)."""
        return self._head(self._trunk(obs_feat, y)[0], self.head.weight[0])

    def input_grad(self, obs_feat: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The second output of `energy_and_grad`, bit for bit, without the energy (a Langevin step needs only
        the gradient)."""
        relu_h, trace = self._trunk(obs_feat, y)
        return self._input_grad(relu_h, trace, self.head.weight[0])

    def _input_grad(
        self, relu_h: torch.Tensor, trace: list[tuple[torch.Tensor, torch.Tensor]], w_out: torch.Tensor
    ) -> torch.Tensor:
        # The ReLU masks 1[x > 0] as sign(relu(x)) of the activations the forward pass already has: one pass
        # instead of a compare and a cast, and exactly the floats 1[x > 0] gives (sign is +0 at +-0 and at NaN).
        # Detached: the masks are constants to the gradient penalty's backward.
        mask = lambda active: torch.sign(active.detach())  # noqa: E731
        grad_h = mask(relu_h) * w_out
        for (relu_in, relu_t), (first, second) in zip(reversed(trace), reversed(self.blocks), strict=True):
            grad_t = torch.matmul(grad_h, second.weight) * mask(relu_t)
            grad_h = grad_h + torch.matmul(grad_t, first.weight) * mask(relu_in)
        return torch.matmul(grad_h, self.proj_y.weight)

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
