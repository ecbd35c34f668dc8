"""The out-of-distribution flag, one rule for the service's answers and `LocalPolicy`'s.

A row is out of distribution when either check says so:

* observation: some coordinate lies more than `sigma` standard deviations outside the range the training
  observations spanned (the card's `obs_low`/`obs_high`; a card of schema 1 has no range, so the distance counts
  from the mean). The standard deviation is the card's `obs_std`, the one the graph standardises with (floored
  where the run set `data.obs_std_floor`). Cheap, and true for far states whatever the energy does there: a ReLU
  energy net can fall without bound away from its data, so a far state may look better than any seen.
* energy (energy models; off unless `--ood-quantile` names a level): the chosen action's energy lies in either
  tail of the training energies the card records (above the quantile at `level`, below the one at 1 - level).
  Those quantiles were measured at the card's sampler defaults from cold chains, so this check applies only to a
  call that ran exactly those settings, all its steps and no warm-started chains: a tilt (eta_inv), fewer chains
  or steps, or a session's kept chains move the chosen energy for reasons of their own. It is off by default
  because InfoNCE trains only the differences of a state's energies over actions, not their level from state to
  state: it flags new combinations of known coordinates, and with them much of what a policy's own episodes visit.

What it does not catch: a state inside the training range in every coordinate (or less than `sigma` beyond it) but
in a combination the data never held, unless the energy check is on and sees it (at the sampler defaults, and
then as often as `bench.ood` measures).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.protocol.card import EnergyQuantiles, ModelCard

# The observation check's default: a coordinate this many standard deviations beyond the training range. At 15 a
# state 20 or more out is always flagged, and bench.ood on kitchen.onnx flags no held-out state and 1.2% of the
# policy's own rollout states (10: 3.3%, the arm knocking objects a little past where the data ever put them).
OOD_SIGMA = 15.0


@dataclass(frozen=True)
class OodRule:
    # Energy tails at this quantile level (and 1 - level); 0 or no quantiles in the card: no energy check.
    level: float
    quantiles: EnergyQuantiles | None
    # Standard deviations beyond the range; 0: no observation check.
    sigma: float
    low: np.ndarray
    high: np.ndarray
    std: np.ndarray

    @classmethod
    def from_card(cls, card: ModelCard, level: float, sigma: float = OOD_SIGMA) -> OodRule | None:
        """The rule for `card` at these settings; None when neither check is on (level 0 or no quantiles, and
        sigma 0): answers then carry no flag."""
        quantiles = card.energy_quantiles if level else None
        if quantiles is None and not sigma:
            return None
        mean = np.asarray(card.obs_mean, dtype=np.float64)
        low = mean if card.obs_low is None else np.asarray(card.obs_low, dtype=np.float64)
        high = mean if card.obs_high is None else np.asarray(card.obs_high, dtype=np.float64)
        return cls(level, quantiles, sigma, low, high, np.asarray(card.obs_std, dtype=np.float64))

    def distance(self, obs: np.ndarray) -> np.ndarray:
        """Per row: the largest distance of a coordinate outside the training range, in standard deviations
        (0 inside it)."""
        obs = np.asarray(obs, dtype=np.float64)
        beyond = np.maximum(np.maximum(self.low - obs, obs - self.high), 0.0)
        return (beyond / self.std).max(axis=1)

    def flags(self, obs: np.ndarray, energies: np.ndarray | None, at_defaults: bool) -> np.ndarray:
        """Per row of `obs` (raw, [B, obs_dim]): out of distribution. `energies`: the chosen actions' (None for
        explicit models); `at_defaults`: the call ran the card's sampler defaults, every step, cold."""
        out = np.zeros(len(obs), dtype=bool)
        if self.sigma:
            out |= self.distance(obs) > self.sigma
        if self.quantiles is not None and energies is not None and at_defaults:
            out |= self.quantiles.flags(energies, self.level)
        return out
