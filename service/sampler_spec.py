"""The tilted Langevin sampler specification, shared by the torch sampler (training) and the numpy/ONNX Runtime
sampler (serving). Both implementations read their constants and step-size schedule from here.

Chains live in the normalised box [-1 - b, 1 + b]^D (b = boundary buffer). For each state, N chains start
uniform in the box, then K steps (IRvS paper, Algorithm 1, with the exponential tilt):

    g  = grad_y [ E(s, y) - eta_inv * G ]
    u  = clip(0.5 * g + sigma * eps, -c, c)        eps ~ N(0, I)
    y  = clip(y - alpha_k * u, box)                alpha_k: polynomial decay alpha_0 -> alpha_K, power p

The chain with the lowest tilted energy E - eta_inv * G is selected per state (``argmin``), or one chain is drawn
from softmax(-(E - eta_inv * G)) (``softmax``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np

SelectRule = Literal["argmin", "softmax"]


@dataclass(frozen=True)
class SamplerSpec:
    # Langevin steps K.
    steps: int = 100
    # Step size at the first step (alpha_0).
    step_size_init: float = 0.5
    # Step size at the last step (alpha_K).
    step_size_final: float = 1e-5
    # Power of the polynomial decay between the two.
    decay_power: float = 2.0
    # Scale sigma of the Gaussian noise added to half the gradient.
    noise_scale: float = 0.5
    # Clip c on each coordinate of the update direction u.
    delta_clip: float = 0.5
    # Boundary buffer b: chains live in [-1 - b, 1 + b].
    boundary_buffer: float = 0.05
    # Chains per state (N).
    num_samples: int = 64
    # Exponential tilt eta^-1 on the return coordinate (0: IBC-style sampling of p(a, G | s)).
    eta_inv: float = 1.0
    # How one chain per state is chosen.
    select: SelectRule = "argmin"

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise ValueError(f"steps must be >= 0, got {self.steps}")
        if self.num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {self.num_samples}")
        if self.step_size_init < 0 or self.step_size_final < 0:
            raise ValueError(
                f"step sizes must be >= 0, got init={self.step_size_init}, final={self.step_size_final}"
            )
        if self.step_size_final > self.step_size_init:
            raise ValueError(
                f"step_size_final ({self.step_size_final}) must not exceed step_size_init ({self.step_size_init})"
            )
        if self.noise_scale < 0 or self.delta_clip <= 0 or self.boundary_buffer < 0 or self.decay_power <= 0:
            raise ValueError(
                "noise_scale and boundary_buffer must be >= 0, delta_clip and decay_power > 0; got "
                f"noise_scale={self.noise_scale}, delta_clip={self.delta_clip}, "
                f"boundary_buffer={self.boundary_buffer}, decay_power={self.decay_power}"
            )
        if not np.isfinite(self.eta_inv) or self.eta_inv < 0:
            raise ValueError(f"eta_inv must be a finite number >= 0, got {self.eta_inv}")
        if self.select not in ("argmin", "softmax"):
            raise ValueError(f"select must be 'argmin' or 'softmax', got {self.select!r}")

    @property
    def box(self) -> tuple[float, float]:
        """The normalised box the chains live in."""
        return -1.0 - self.boundary_buffer, 1.0 + self.boundary_buffer

    def step_sizes(self) -> np.ndarray:
        """alpha_k for k = 0..K-1: (alpha_0 - alpha_K) * (1 - k / (K - 1))^p + alpha_K, as float64."""
        if self.steps == 0:
            return np.zeros(0)
        if self.steps == 1:
            return np.array([self.step_size_init])
        frac = 1.0 - np.arange(self.steps, dtype=np.float64) / (self.steps - 1)
        return (self.step_size_init - self.step_size_final) * frac**self.decay_power + self.step_size_final

    def replace(self, **changes: Any) -> SamplerSpec:
        """A copy with some fields changed (None values are ignored)."""
        merged = asdict(self)
        merged.update({k: v for k, v in changes.items() if v is not None})
        return SamplerSpec(**merged)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
