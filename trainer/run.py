"""A run folder: resolved config, dataset facts, metrics and checkpoints; and loading a trained policy back."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from clients.rollout import normalized_score
from service.protocol.normalization import Normalization
from trainer.algos import Algorithm, build_algorithm
from trainer.config import TrainConfig
from trainer.data.loaders import OfflineDataset

# The run folder's file names live with its rules (torch-free); importers here keep their names.
from trainer.run_folder import CHECKPOINT_FILE as CHECKPOINT_FILE
from trainer.run_folder import CONFIG_FILE as CONFIG_FILE
from trainer.run_folder import DATASET_FILE as DATASET_FILE
from trainer.run_folder import METRICS_FILE as METRICS_FILE


@dataclass
class DatasetInfo:
    """What a trained policy needs to remember about its data (for eval, export and the model card)."""

    dataset_id: str
    source: str
    env_id: str | None
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    max_episode_steps: int | None = None
    obs_keys: list[str] | None = None
    obs_dim: int = 0
    act_dim: int = 0
    # Raw action bounds of the environment (None when unbounded or unknown).
    env_action_low: list[float] | None = None
    env_action_high: list[float] | None = None
    ref_min_score: float | None = None
    ref_max_score: float | None = None
    return_definition: str = "average"
    # H_max of the average return definition.
    horizon: int = 0
    num_transitions: int = 0

    @classmethod
    def from_dataset(cls, dataset: OfflineDataset, return_definition: str, horizon: int) -> DatasetInfo:
        return cls(
            dataset_id=dataset.dataset_id,
            source=dataset.source,
            env_id=dataset.env_id,
            env_kwargs=dataset.env_kwargs,
            max_episode_steps=dataset.max_episode_steps,
            obs_keys=dataset.obs_keys,
            obs_dim=dataset.obs_dim,
            act_dim=dataset.act_dim,
            env_action_low=dataset.action_low,
            env_action_high=dataset.action_high,
            ref_min_score=dataset.ref_min_score,
            ref_max_score=dataset.ref_max_score,
            return_definition=return_definition,
            horizon=horizon,
            num_transitions=dataset.num_transitions,
        )

    def normalized_score(self, total_return: float) -> float | None:
        return normalized_score(total_return, self.ref_min_score, self.ref_max_score)


@dataclass
class TrainedPolicy:
    """A run loaded for use: the algorithm in eval mode and everything recorded beside it."""

    config: TrainConfig
    algorithm: Algorithm
    normalization: Normalization
    dataset: DatasetInfo
    step: int
    run_dir: Path


def save_json(path: Path, payload: Any) -> None:
    path.write_text(json.dumps(payload, indent=2) + "\n")


def load_policy(run_dir: Path | str) -> TrainedPolicy:
    run_dir = Path(run_dir)
    checkpoint_path = run_dir / CHECKPOINT_FILE
    if not checkpoint_path.is_file():
        raise FileNotFoundError(
            f"{run_dir} has no {CHECKPOINT_FILE}; train one with `trainer fit --out {run_dir}`"
        )
    checkpoint = torch.load(checkpoint_path, map_location="cpu", weights_only=True)
    config = TrainConfig.load(run_dir / CONFIG_FILE)
    dataset = DatasetInfo(**json.loads((run_dir / DATASET_FILE).read_text()))
    normalization = Normalization.from_dict(checkpoint["normalization"])
    algorithm = build_algorithm(config, dataset.obs_dim, dataset.act_dim, normalization)
    algorithm.load_state_dict(checkpoint["model"])
    algorithm.eval()
    return TrainedPolicy(config, algorithm, normalization, dataset, int(checkpoint["step"]), run_dir)
