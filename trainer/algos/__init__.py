"""Algorithms: IRvS and IBC (energy models), BC, RvS (learned return) and RvS with a hand-set target return.
`build_algorithm` is the registry."""

from __future__ import annotations

from service.protocol.normalization import Normalization
from trainer.algos.base import Algorithm, PolicyOutput
from trainer.algos.ebm import EnergyPolicy
from trainer.algos.explicit import BCPolicy, RvSPolicy
from trainer.config import TrainConfig

__all__ = ["Algorithm", "PolicyOutput", "build_algorithm"]


def build_algorithm(
    config: TrainConfig, obs_dim: int, act_dim: int, normalization: Normalization
) -> Algorithm:
    """The algorithm named by `config.algo`, with its networks built and the observation statistics loaded."""
    algo: Algorithm
    if config.algo in ("irvs", "ibc"):
        algo = EnergyPolicy(config, obs_dim, act_dim)
    elif config.algo == "bc":
        algo = BCPolicy(config, obs_dim, act_dim)
    elif config.algo in ("rvs", "rvs-target"):
        algo = RvSPolicy(config, obs_dim, act_dim, normalization)
    else:
        raise ValueError(f"unknown algorithm {config.algo!r}")
    algo.standardizer().set_from(normalization)
    return algo
