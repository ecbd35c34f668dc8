"""The energy network E(s, y), y = (a, G) for IRvS or y = a for IBC, with its input gradient written by hand.

One definition serves training, the torch Langevin sampler, ONNX export and the tests:

    x0 = standardise(s) @ P_s^T + p_s                  (once per state)
    h  = x0[:, None, :] + y @ P_y^T                     (per chain, broadcast over the N chains)
    h  = h + W2 f(W1 f(h) + b1) + b2                    (depth / 2 pre-activation residual blocks)
    E  = w_o . f(h) + b_o

f is ReLU (the paper's; E is then piecewise linear in y, its minima at the kinks) or SiLU x * sigmoid(x) (smooth:
E has curved minima whose gradient vanishes there). Spectral norm sits on every dense layer when asked.
`energy_and_grad` returns E and dE/dy by the chain rule through f's slopes, in plain tensor ops: torch's ONNX
exporter cannot export `autograd.grad`, and the same ops stay differentiable with respect to the parameters, which
the gradient penalty needs.
"""

from __future__ import annotations

import torch
from torch import nn

from trainer.config import check_activation
from trainer.models.layers import ObsStandardizer, dense

# One layer's pre-activation x and its output f(x): the backward's slope f'(x) is read from them.
Trace = list[tuple[tuple[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]]


class EnergyNet(nn.Module):
    def __init__(
        self,
        obs_dim: int,
        y_dim: int,
        width: int,
        depth: int,
        spectral_norm: bool = True,
        activation: str = "relu",
    ) -> None:
        super().__init__()
        if depth % 2:
            raise ValueError(f"depth must be even (residual blocks of two layers), got {depth}")
        check_activation(activation)
        self.obs_dim, self.y_dim, self.width, self.depth = obs_dim, y_dim, width, depth
        self.activation = activation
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

    def _f(self, x: torch.Tensor) -> torch.Tensor:
        # SiLU as x * sigmoid(x), two ops every ONNX opset and runtime has.
        return torch.relu(x) if self.activation == "relu" else x * torch.sigmoid(x)

    def _slope(self, x: torch.Tensor, fx: torch.Tensor) -> torch.Tensor:
        """f'(x) from x and f(x)."""
        if self.activation == "relu":
            # The ReLU masks 1[x > 0] as sign(relu(x)) of the activations the forward pass already has: one pass
            # instead of a compare and a cast, and exactly the floats 1[x > 0] gives (sign is +0 at +-0 and at
            # NaN). Detached: the masks are constants to the gradient penalty's backward.
            return torch.sign(fx.detach())
        # silu'(x) = s + x s (1 - s) = s + f(x) (1 - s), s = sigmoid(x); it moves with the parameters.
        s = torch.sigmoid(x)
        return s + fx * (1 - s)

    def _trunk(
        self, obs_feat: torch.Tensor, y: torch.Tensor
    ) -> tuple[tuple[torch.Tensor, torch.Tensor], Trace]:
        """The residual trunk: (h, f(h)) after the last block [B, N, width], and each block's ((h_in, f(h_in)),
        (t, f(t))), what the hand-written backward takes f's slopes from."""
        h = obs_feat.unsqueeze(1) + torch.matmul(y, self.proj_y.weight.t())
        trace: Trace = []
        for first, second in self.blocks:
            f_h = self._f(h)
            t = torch.matmul(f_h, first.weight.t()) + first.bias
            f_t = self._f(t)
            trace.append(((h, f_h), (t, f_t)))
            h = h + torch.matmul(f_t, second.weight.t()) + second.bias
        return (h, self._f(h)), trace

    def _head(self, f_h: torch.Tensor, w_out: torch.Tensor) -> torch.Tensor:
        return torch.matmul(f_h, w_out) + self.head.bias[0]

    def energy_and_grad(self, obs_feat: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs_feat [B, width], y [B, N, y_dim] -> energy [B, N], dE/dy [B, N, y_dim]."""
        # Each weight is read as often as before the split (a spectral-norm weight read in training mode outside
        # parametrize.cached() runs a power iteration).
        last, trace = self._trunk(obs_feat, y)
        w_out = self.head.weight[0]
        return self._head(last[1], w_out), self._input_grad(last, trace, w_out)

    def trunk_energy(self, obs_feat: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The first output of `energy_and_grad`, bit for bit, without the input gradient (a Langevin chain's
        last evaluation needs only the energy). It reads each weight once where `energy_and_grad` reads the
        trunk's twice: the same values only where spectral norm does not iterate (eval mode, cached weights)."""
        return self._head(self._trunk(obs_feat, y)[0][1], self.head.weight[0])

    def input_grad(self, obs_feat: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The second output of `energy_and_grad`, bit for bit, without the energy (a Langevin step needs only
        the gradient)."""
        last, trace = self._trunk(obs_feat, y)
        return self._input_grad(last, trace, self.head.weight[0])

    def _input_grad(
        self, last: tuple[torch.Tensor, torch.Tensor], trace: Trace, w_out: torch.Tensor
    ) -> torch.Tensor:
        grad_h = self._slope(*last) * w_out
        for (h_in, t), (first, second) in zip(reversed(trace), reversed(self.blocks), strict=True):
            grad_t = torch.matmul(grad_h, second.weight) * self._slope(*t)
            grad_h = grad_h + torch.matmul(grad_t, first.weight) * self._slope(*h_in)
        return torch.matmul(grad_h, self.proj_y.weight)

    def energy(self, obs_feat: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Energy alone, no input gradient: the autograd reference for the hand-written backward (tests, the export
        check) and energy landscapes for plots."""
        h = obs_feat.unsqueeze(1) + torch.matmul(y, self.proj_y.weight.t())
        for first, second in self.blocks:
            h = h + second(self._f(first(self._f(h))))
        return self.head(self._f(h)).squeeze(-1)

    def forward(self, obs: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw obs [B, obs_dim], y [B, N, y_dim] -> (energy [B, N], dE/dy [B, N, y_dim])."""
        return self.energy_and_grad(self.encode_obs(obs), y)
