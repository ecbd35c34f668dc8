"""d3rlpy's IQL, TD3+BC and CQL on this project's data, under this project's units, budget and evaluation.

The `baselines` extra (`pip install -e '.[baselines]'`, d3rlpy 2.7.0) holds the algorithms; nothing here
re-implements them. This module only adapts:

- data: the episodes come from `trainer.data.loaders.load_offline_dataset` (Minari's extra reset observation is
  already dropped there; d3rlpy's own Minari loader is off by one on observations), one `d3rlpy.dataset.Episode`
  each. A time-limited episode gives d3rlpy no next observation for its last step, so that transition is not
  used for TD targets (d3rlpy's `BasicTransitionPicker` rule); a terminated one ends on a zero next state.
- units: the observation standardisation and action scaling are the project's own `Normalization` (fitted by
  `build_transitions`, exactly as the project's methods get it), given to d3rlpy as `StandardObservationScaler`
  and `MinMaxActionScaler`. No reward scaling: the datasets here have sparse rewards of 0/1 per step (PointMaze)
  and 0-4 tasks (kitchen), and the algorithms' papers scale rewards only for the locomotion suites.
- budget: `train_for` runs `update` on sampled batches until a CPU-second budget (process time) is spent,
  saving the model at given fractions of it (the learning curve).
- evaluation: `load_d3rlpy_policy` returns a `TrainedPolicy` whose `act` is d3rlpy's deterministic `predict`,
  so `trainer.evaluate.evaluate` rolls it out with the same episodes, seeds and normalised score.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from service.protocol.normalization import Normalization
from service.protocol.sampler import SamplerSpec
from trainer.algos.base import PolicyOutput
from trainer.config import DataConfig
from trainer.data.loaders import OfflineDataset
from trainer.data.transitions import build_transitions
from trainer.run import DATASET_FILE, DatasetInfo, TrainedPolicy, save_json

D3RLPY_ALGOS = ("iql", "td3bc", "cql")
MODEL_FILE = "model.d3"
META_FILE = "d3rlpy.json"


def _require_d3rlpy() -> Any:
    # d3rlpy (the optional 'baselines' extra) only where a baseline is built or loaded, here and below.
    try:
        import d3rlpy
    except ImportError:
        raise ImportError(
            "the d3rlpy baselines need the optional 'baselines' extra: pip install -e '.[baselines]'"
        ) from None
    return d3rlpy


def replay_buffer(dataset: OfflineDataset) -> Any:
    """The project's episodes as a d3rlpy ReplayBuffer (observations as the project's loader gives them)."""
    d3rlpy = _require_d3rlpy()
    episodes = [
        d3rlpy.dataset.Episode(
            observations=e.observations.astype(np.float32),
            actions=e.actions.astype(np.float32),
            rewards=e.rewards.astype(np.float32).reshape(-1, 1),
            terminated=bool(e.terminated),
        )
        for e in dataset.episodes
    ]
    return d3rlpy.dataset.ReplayBuffer(d3rlpy.dataset.InfiniteBuffer(), episodes=episodes)


def make_algo(name: str, normalization: Normalization, *, batch_size: int = 256) -> Any:
    """A d3rlpy algorithm (defaults of d3rlpy 2.7.0 otherwise) with the project's observation and action units."""
    d3rlpy = _require_d3rlpy()
    obs_scaler = d3rlpy.preprocessing.StandardObservationScaler(
        mean=np.asarray(normalization.obs_mean, dtype=np.float32),
        std=np.asarray(normalization.obs_std, dtype=np.float32),
    )
    low = np.asarray(normalization.action_low, dtype=np.float32)
    high = np.asarray(normalization.action_high, dtype=np.float32)
    # The project maps a constant action dimension to 0 with a unit half-range; d3rlpy would divide by zero.
    high = np.where(high - low < 1e-6, low + 2.0, high)
    act_scaler = d3rlpy.preprocessing.MinMaxActionScaler(minimum=low, maximum=high)
    common = {"observation_scaler": obs_scaler, "action_scaler": act_scaler, "batch_size": batch_size}
    if name == "iql":
        config = d3rlpy.algos.IQLConfig(**common)
    elif name == "td3bc":
        config = d3rlpy.algos.TD3PlusBCConfig(**common)
    elif name == "cql":
        config = d3rlpy.algos.CQLConfig(**common)
    else:
        raise ValueError(f"d3rlpy algorithm must be one of {', '.join(D3RLPY_ALGOS)}, got {name!r}")
    return config.create(device="cpu:0")


@dataclass
class BudgetRun:
    steps: int
    cpu_seconds: float
    # (fraction of the budget, steps, CPU seconds, model file) per saved point, the last one at 1.0.
    checkpoints: list[dict[str, Any]]


def train_for(
    name: str,
    dataset: OfflineDataset,
    out: Path,
    *,
    seed: int,
    cpu_seconds: float,
    fractions: tuple[float, ...] = (1.0,),
    batch_size: int = 256,
    data: DataConfig | None = None,
) -> BudgetRun:
    """Train d3rlpy's `name` until `cpu_seconds` of process time are spent; save the model under `out` at each
    fraction of the budget (out/model.d3 is the final one) and write what a policy needs to be loaded back."""
    d3rlpy = _require_d3rlpy()
    if cpu_seconds <= 0:
        raise ValueError(f"cpu_seconds must be > 0, got {cpu_seconds}")
    out.mkdir(parents=True, exist_ok=True)
    d3rlpy.seed(seed)
    torch.manual_seed(seed)
    data = data or DataConfig()
    transitions = build_transitions(dataset, data)
    normalization = transitions.normalization
    info = DatasetInfo.from_dataset(dataset, data.return_definition, transitions.horizon)
    save_json(out / DATASET_FILE, info.__dict__)
    buffer = replay_buffer(dataset)
    algo = make_algo(name, normalization, batch_size=batch_size)
    algo.build_with_dataset(buffer)
    marks = sorted(set(float(f) for f in fractions) | {1.0})
    checkpoints: list[dict[str, Any]] = []
    started = time.process_time()
    steps = 0
    while marks:
        batch = buffer.sample_transition_batch(batch_size)
        algo.update(batch)
        steps += 1
        spent = time.process_time() - started
        while marks and spent >= marks[0] * cpu_seconds:
            fraction = marks.pop(0)
            file = MODEL_FILE if fraction == 1.0 else f"model-{fraction:g}.d3"
            algo.save(str(out / file))
            checkpoints.append({"fraction": fraction, "steps": steps, "cpu_seconds": spent, "file": file})
    spent = time.process_time() - started
    meta = {
        "algo": name,
        "seed": seed,
        "steps": steps,
        "batch_size": batch_size,
        "samples": steps * batch_size,
        "cpu_seconds": spent,
        "checkpoints": checkpoints,
        "normalization": normalization.to_dict(),
        "d3rlpy": d3rlpy.__version__,
    }
    (out / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    return BudgetRun(steps, spent, checkpoints)


class D3rlpyActor(torch.nn.Module):
    """A d3rlpy policy behind the project's `Algorithm.act`: raw observations in, normalised actions out."""

    name = "d3rlpy"
    is_energy_model = False
    uses_return = False

    def __init__(self, learnable: Any, normalization: Normalization) -> None:
        super().__init__()
        self.learnable = learnable
        self.normalization = normalization

    @torch.no_grad()
    def act(
        self, obs: torch.Tensor, spec: SamplerSpec, generator: torch.Generator | None = None
    ) -> PolicyOutput:
        raw = self.learnable.predict(obs.numpy().astype(np.float32))
        return PolicyOutput(action=torch.from_numpy(self.normalization.normalize_action(raw)))


@dataclass
class _InferenceOnly:
    """What evaluation reads from a run's config: the sampler settings (unused by a d3rlpy policy)."""

    inference: SamplerSpec


def load_d3rlpy_policy(run_dir: Path, file: str = MODEL_FILE) -> TrainedPolicy:
    """A d3rlpy run folder (from `train_for`) as a TrainedPolicy that `trainer.evaluate.evaluate` rolls out."""
    d3rlpy = _require_d3rlpy()
    meta = json.loads((run_dir / META_FILE).read_text())
    info = DatasetInfo(**json.loads((run_dir / DATASET_FILE).read_text()))
    normalization = Normalization.from_dict(meta["normalization"])
    learnable = d3rlpy.load_learnable(str(run_dir / file), device="cpu:0")
    actor = D3rlpyActor(learnable, normalization)
    step = next((c["steps"] for c in meta["checkpoints"] if c["file"] == file), meta["steps"])
    return TrainedPolicy(
        _InferenceOnly(SamplerSpec()),  # type: ignore[arg-type]
        actor,  # type: ignore[arg-type]
        normalization,
        info,
        int(step),
        run_dir,
    )
