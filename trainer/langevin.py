"""The tilted Langevin sampler in torch (training counter-examples and offline evaluation).

The spec, its constants and its step-size schedule live in `service.protocol.sampler`; the numpy/ONNX Runtime
implementation in `service.sampler` follows the same spec and a test holds the two equal under fixed noise.
Everything is vectorised over batch x chains: one call of `energy_grad` per step for all of them. The chains
live on the device of the tensors given; every random draw comes from the CPU generator and is moved there
(`trainer.device.to_device`), so a seed draws the same numbers on every device.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from service.protocol.sampler import SamplerSpec
from trainer.device import to_device

EnergyGrad = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
OneOutput = Callable[[torch.Tensor], torch.Tensor]


def box_bounds(dim: int, spec: SamplerSpec, has_return: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-coordinate (low [dim], high [dim]): the action box [-1 - b, 1 + b], and [-1, 1] for the return."""
    low, high = spec.box
    lows, highs = torch.full((dim,), low), torch.full((dim,), high)
    if has_return:
        lows[-1], highs[-1] = spec.return_box
    return lows, highs


def uniform_init(
    batch: int,
    chains: int,
    dim: int,
    spec: SamplerSpec,
    generator: torch.Generator | None = None,
    *,
    has_return: bool = False,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Chains drawn uniformly in the box: low + (high - low) * U per coordinate (see `box_bounds`), on `device`."""
    low, high = box_bounds(dim, spec, has_return)
    u = torch.rand(batch, chains, dim, generator=generator)
    return to_device(low + (high - low) * u, torch.device(device))


def tilt_vector(dim: int, eta_inv: float, has_return: bool) -> torch.Tensor:
    """d/dy of -eta_inv * G: zero on the action coordinates, -eta_inv on the return (the last coordinate)."""
    tilt = torch.zeros(dim)
    if has_return and eta_inv:
        tilt[-1] = -eta_inv
    return tilt


def tilted(energy: torch.Tensor, y: torch.Tensor, eta_inv: float, has_return: bool) -> torch.Tensor:
    """E - eta_inv * G, the quantity the chains descend and the selection ranks."""
    if has_return and eta_inv:
        return energy - eta_inv * y[..., -1]
    return energy


def langevin(
    energy_grad: EnergyGrad,
    y: torch.Tensor,
    spec: SamplerSpec,
    *,
    has_return: bool,
    eta_inv: float | None = None,
    noise: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    grad_only: OneOutput | None = None,
    energy_only: OneOutput | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Run K steps from chains `y` [B, N, D]; return the final chains and their (untilted) energy [B, N].

    `noise`, when given, is the whole sequence eps [K, B, N, D] (for parity tests); otherwise it is drawn from
    `generator`. `grad_only` and `energy_only`, when given, return bit for bit the gradient and the energy that
    `energy_grad` does, for less work: the steps need only the gradient, the last evaluation only the energy.
    """
    grad_of = grad_only or (lambda v: energy_grad(v)[1])
    energy_of = energy_only or (lambda v: energy_grad(v)[0])
    eta = spec.eta_inv if eta_inv is None else eta_inv
    low, high = (b.to(y.device, y.dtype) for b in box_bounds(y.shape[-1], spec, has_return))
    tilt = tilt_vector(y.shape[-1], eta, has_return).to(y.device, y.dtype)
    sizes = spec.step_sizes()
    if noise is not None and noise.shape != (len(sizes), *y.shape):
        raise ValueError(f"noise must have shape {(len(sizes), *y.shape)}, got {tuple(noise.shape)}")
    for k, alpha in enumerate(sizes):
        grad = grad_of(y)
        if noise is not None:
            eps = noise[k].to(y.device)
        else:
            eps = to_device(torch.randn(y.shape, generator=generator, dtype=y.dtype), y.device)
        u = torch.clamp(0.5 * (grad + tilt) + spec.noise_scale * eps, -spec.delta_clip, spec.delta_clip)
        y = torch.minimum(torch.maximum(y - float(alpha) * u, low), high)
    return y, energy_of(y)


def select_chains(
    y: torch.Tensor,
    energy: torch.Tensor,
    *,
    has_return: bool,
    eta_inv: float,
    rule: str,
    generator: torch.Generator | None = None,
    start: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One chain per state (`service.protocol.sampler` defines the rules): argmin of the tilted energy, a draw
    from softmax(-tilted energy), or (``sample``) a draw weighted by the tilted energy at the chains' starts,
    `start` = (y0 [B, N, D], energy at y0 [B, N]). Returns (y [B, D], energy [B])."""
    score = tilted(energy, y, eta_inv, has_return)
    if rule == "argmin":
        index = torch.argmin(score, dim=1)
    elif rule in ("softmax", "sample"):
        if rule == "sample":
            if start is None:
                raise ValueError("select='sample' needs the chains' starts and their energies")
            score = tilted(start[1], start[0], eta_inv, has_return)
        # The draw on the CPU, where the generator is.
        probs = torch.softmax(-score.double(), dim=1).cpu()
        index = torch.multinomial(probs, 1, generator=generator).squeeze(1).to(y.device)
    else:
        raise ValueError(f"select must be 'argmin', 'softmax' or 'sample', got {rule!r}")
    rows = torch.arange(y.shape[0], device=y.device)
    return y[rows, index], energy[rows, index]
