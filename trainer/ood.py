"""The card's energy quantiles, for the service's out-of-distribution flag: the energy of the action the service
would choose, on states of the training data, through the exported graph and the service's own sampler at the
card's sampler defaults (fp32). An energy model gives the data's states low energies at its chosen actions; a
state unlike them tends to leave every chain at a higher energy (`python -m bench.ood` measures how well)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from service.model import load_model
from service.protocol.card import ENERGY_QUANTILE_LEVELS, EnergyQuantiles
from service.sampler import Sampler

# Dataset states the quantiles are computed on (0.999 then rests on about one state), and per sampler call.
QUANTILE_STATES = 1024
_CHUNK = 256


def chosen_energies(path: Path | str, states: np.ndarray, *, seed: int = 0) -> np.ndarray:
    """Energy of the chosen action for each state: the exported model served as `irvs-service` serves it
    (fp32, the card's sampler defaults), `seed` fixing each chunk's chains."""
    sampler = Sampler(load_model(Path(path), threads=1, precision="fp32"))
    parts = [
        sampler.sample(states[i : i + _CHUNK], seed=seed + i).energies for i in range(0, len(states), _CHUNK)
    ]
    return np.concatenate([np.asarray(p, dtype=np.float64) for p in parts])


def energy_quantiles(path: Path | str, states: np.ndarray, *, seed: int = 0) -> EnergyQuantiles:
    energies = chosen_energies(path, states, seed=seed)
    values = np.quantile(energies, ENERGY_QUANTILE_LEVELS)
    return EnergyQuantiles(
        states=len(states),
        seed=seed,
        quantiles={f"{level:g}": float(v) for level, v in zip(ENERGY_QUANTILE_LEVELS, values, strict=True)},
    )
