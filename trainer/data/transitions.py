"""Flat (s, a, G) arrays built from episodes, normalised once, and the seeded batch sampler."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from service.protocol.normalization import Normalization
from trainer.config import DataConfig
from trainer.data.episodes import returns_to_go
from trainer.data.loaders import DatasetError, OfflineDataset
from trainer.device import to_device


@dataclass
class Transitions:
    """Training tensors: raw observations (the networks standardise them inside, as the exported graph does),
    actions min-max scaled to [-1, 1] and returns scaled to [-1, 1] by `DataConfig.return_scaling`."""

    obs: torch.Tensor  # [M, obs_dim]
    actions: torch.Tensor  # [M, act_dim]
    returns: torch.Tensor  # [M, 1]
    normalization: Normalization
    # H_max used for the average return definition.
    horizon: int

    def __len__(self) -> int:
        return len(self.obs)

    def to(self, device: torch.device) -> Transitions:
        """The same transitions with their tensors on `device`."""
        return dataclasses.replace(
            self, obs=self.obs.to(device), actions=self.actions.to(device), returns=self.returns.to(device)
        )

    def sample(
        self, batch_size: int, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        # Indices from the CPU generator (the same draws on every device), gathered where the data lives.
        index = to_device(torch.randint(len(self), (batch_size,), generator=generator), self.obs.device)
        return self.obs[index], self.actions[index], self.returns[index]


def build_transitions(
    dataset: OfflineDataset,
    config: DataConfig,
    *,
    normalization: Normalization | None = None,
    horizon: int | None = None,
) -> Transitions:
    """(s, a, G) of every step; `normalization` and `horizon` default to the ones fitted on these episodes
    (pass the training set's to build held-out transitions in the same units)."""
    if not dataset.episodes:
        raise DatasetError(f"dataset {dataset.source!r} holds no episodes")
    horizon = (
        horizon
        or config.max_episode_steps
        or dataset.max_episode_steps
        or max(len(e) for e in dataset.episodes)
    )
    longest = max(len(e) for e in dataset.episodes)
    if config.return_definition == "average" and horizon < longest:
        raise DatasetError(
            f"max_episode_steps is {horizon} but the longest episode has {longest} steps; raise data.max_episode_steps"
        )
    obs = np.concatenate([e.observations for e in dataset.episodes]).astype(np.float64)
    act = np.concatenate([e.actions for e in dataset.episodes]).astype(np.float64)
    ret = np.concatenate(
        [returns_to_go(e.rewards, config.return_definition, horizon) for e in dataset.episodes]
    )
    if normalization is not None:  # held-out episodes in the training set's units
        norm = normalization
        normalized_returns = norm.normalize_return(ret)
        if config.return_scaling == "percentile":
            normalized_returns = np.clip(normalized_returns, -1.0, 1.0).astype(np.float32)
    else:
        norm = Normalization.fit(obs, act, ret, obs_std_floor=config.obs_std_floor)
        normalized_returns = norm.normalize_return(ret)
        if config.return_scaling == "percentile":
            # The chosen percentiles map to -1 and 1; the returns beyond them are clipped onto the ends.
            low, high = np.percentile(ret, config.return_percentiles)
            if high - low > 0:
                norm = dataclasses.replace(norm, return_low=float(low), return_high=float(high))
            normalized_returns = np.clip(norm.normalize_return(ret), -1.0, 1.0).astype(np.float32)
    return Transitions(
        obs=torch.from_numpy(obs.astype(np.float32)),
        actions=torch.from_numpy(norm.normalize_action(act)),
        returns=torch.from_numpy(normalized_returns).unsqueeze(1),
        normalization=norm,
        horizon=int(horizon),
    )
