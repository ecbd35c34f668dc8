"""The counter-example proposal of ranking NCE: q(y | s) = u * uniform(box) + (1 - u) * mean_m N(y; c_m, scale^2 I)
around centres c_m (the Langevin chains' ends), its draws and its log density.

InfoNCE with counter-examples drawn from q and every logit corrected by -log q(y) has its optimum at
E = -log p(y | s) + c(s) for any q that covers the data (Ma and Collins, 2018), so the centres may sit at the
model's modes without biasing where the learned minimum lands.
"""

from __future__ import annotations

import math

import torch


def proposal_draws(
    centres: torch.Tensor,
    count: int,
    scale: float,
    uniform: float,
    low: torch.Tensor,
    high: torch.Tensor,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """centres [B, M, D] -> `count` draws from q per state [B, count, D] (the Gaussian ones are not clipped to
    the box: clipping would put mass on its faces that the density below does not have)."""
    batch, chains, dim = centres.shape
    device, dtype = centres.device, centres.dtype
    pick = torch.randint(chains, (batch, count), generator=generator).to(device)
    around = torch.gather(centres, 1, pick.unsqueeze(-1).expand(batch, count, dim))
    gauss = around + scale * torch.randn(batch, count, dim, generator=generator, dtype=dtype).to(device)
    box = low + (high - low) * torch.rand(batch, count, dim, generator=generator, dtype=dtype).to(device)
    from_box = (torch.rand(batch, count, 1, generator=generator) < uniform).to(device)
    return torch.where(from_box, box, gauss)


def proposal_log_density(
    y: torch.Tensor,
    centres: torch.Tensor,
    scale: float,
    uniform: float,
    low: torch.Tensor,
    high: torch.Tensor,
) -> torch.Tensor:
    """log q(y) [B, K] of points y [B, K, D] under the mixture around centres [B, M, D]."""
    dim = y.shape[-1]
    chains = centres.shape[1]
    inside = ((y >= low) & (y <= high)).all(dim=-1)
    log_box = math.log(uniform) - torch.log(high - low).sum()
    log_uniform = torch.where(inside, log_box, torch.full_like(log_box, -math.inf))
    sq = torch.cdist(y, centres).pow(2)
    log_norm = -0.5 * dim * math.log(2 * math.pi * scale**2) - math.log(chains)
    log_gauss = torch.logsumexp(-sq / (2 * scale**2), dim=-1) + log_norm
    if uniform >= 1:
        return log_uniform
    return torch.logaddexp(log_uniform, log_gauss + math.log1p(-uniform))
