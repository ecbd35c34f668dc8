"""Building blocks shared by every network: observation standardisation and (spectrally normalised) dense layers."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils import parametrizations, parametrize

from service.protocol.normalization import Normalization


class ObsStandardizer(nn.Module):
    """(obs - mean) / std with the dataset's statistics as buffers, so exported graphs take raw observations."""

    def __init__(self, obs_dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(obs_dim))
        self.register_buffer("std", torch.ones(obs_dim))

    def set_from(self, norm: Normalization) -> None:
        self.mean.copy_(torch.tensor(norm.obs_mean, dtype=torch.float32))
        self.std.copy_(torch.tensor(norm.obs_std, dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.mean) / self.std


def dense(in_dim: int, out_dim: int, *, bias: bool = True, spectral_norm: bool = False) -> nn.Linear:
    layer = nn.Linear(in_dim, out_dim, bias=bias)
    if spectral_norm:
        parametrizations.spectral_norm(layer)
    return layer


def fold_spectral_norm(module: nn.Module) -> nn.Module:
    """Replace every spectral-norm parametrisation by its current value W / sigma (in place), for export.

    Fold a model rebuilt from its state dict, never a `copy.deepcopy`: a deep copy shares the class torch
    generates for a parametrised module, and removing the parametrisation from one breaks the other.
    """
    for layer in module.modules():
        if isinstance(layer, nn.Linear) and parametrize.is_parametrized(layer, "weight"):
            parametrize.remove_parametrizations(layer, "weight", leave_parametrized=True)
    return module


class MLP(nn.Module):
    """ReLU MLP: in -> width (x depth) -> out."""

    def __init__(self, in_dim: int, out_dim: int, width: int, depth: int) -> None:
        super().__init__()
        if depth < 1:
            raise ValueError(f"an MLP needs at least one hidden layer, got depth={depth}")
        dims = [in_dim] + [width] * depth
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            layers += [nn.Linear(a, b), nn.ReLU()]
        layers.append(nn.Linear(dims[-1], out_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)
