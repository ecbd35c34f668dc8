"""Typed training configuration. Imports no torch, so a config can be checked without building a model.

Presets:
    ``paper``  the values of the IRvS paper's appendix tables (512x8 energy net, 100 Langevin steps, batch 512).
    ``cpu``    the default here: the same method sized for a 2-core CPU.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from service.protocol.sampler import SamplerSpec

ALGORITHMS = ("irvs", "ibc", "bc", "rvs", "rvs-target")
Algorithm = Literal["irvs", "ibc", "bc", "rvs", "rvs-target"]
ReturnDefinition = Literal["average", "cumulative"]
# Inference tilt per algorithm where it differs from the sampler default: RvS's tilt lives on a 101-atom
# categorical, and the paper uses eta_inv = 10 for it.
DEFAULT_ETA_INV = {"rvs": 10.0}


@dataclass
class DataConfig:
    # "average": G_t = sum_{t'>=t} r / (H_max - t) as in RvS; "cumulative": G_t = sum_{t'>=t} r.
    return_definition: ReturnDefinition = "average"
    # H_max for the average definition; None takes the longest episode in the dataset.
    max_episode_steps: int | None = None
    # Fraction of episodes held out for validation loss (0 disables it).
    validation_fraction: float = 0.0

    def __post_init__(self) -> None:
        if self.return_definition not in ("average", "cumulative"):
            raise ValueError(
                f"return_definition must be 'average' or 'cumulative', got {self.return_definition!r}"
            )
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {self.max_episode_steps}")
        if not 0.0 <= self.validation_fraction < 1.0:
            raise ValueError(f"validation_fraction must be in [0, 1), got {self.validation_fraction}")


@dataclass
class NetworkConfig:
    # Hidden width of every dense layer.
    width: int = 256
    # Number of width x width dense layers after the input projection (even: they pair into residual blocks).
    depth: int = 2
    # Spectral normalisation on every dense layer (the paper's layer type).
    spectral_norm: bool = True

    def __post_init__(self) -> None:
        if self.width < 1:
            raise ValueError(f"width must be >= 1, got {self.width}")
        if self.depth < 0 or self.depth % 2:
            raise ValueError(
                f"depth must be a non-negative even number (residual blocks of 2), got {self.depth}"
            )


@dataclass
class OptimConfig:
    # Adam learning rate.
    lr: float = 1e-3
    # Multiply the learning rate by this factor every `lr_decay_steps` steps.
    lr_decay: float = 0.99
    # Steps between learning-rate decays.
    lr_decay_steps: int = 100
    # Transitions per gradient step.
    batch_size: int = 256
    # Gradient steps in a run.
    steps: int = 3000
    # Clip the global gradient norm (None: no clipping).
    grad_clip: float | None = None

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not 0 < self.lr_decay <= 1:
            raise ValueError(f"lr_decay must be in (0, 1], got {self.lr_decay}")
        if self.lr_decay_steps < 1 or self.batch_size < 1 or self.steps < 0:
            raise ValueError(
                f"lr_decay_steps and batch_size must be >= 1 and steps >= 0, got "
                f"{self.lr_decay_steps}, {self.batch_size}, {self.steps}"
            )


@dataclass
class EBMConfig:
    # Counter-examples per positive in the InfoNCE loss.
    num_counter_examples: int = 8
    # Langevin schedule used to draw counter-examples during training (eta_inv is ignored there: always 0).
    train_sampler: SamplerSpec = field(default_factory=lambda: SamplerSpec(steps=20))
    # Weight of the gradient penalty mean(max(0, ||grad_y E||_inf - margin)^2) on the final chain step.
    grad_penalty_weight: float = 1.0
    # Margin of the gradient penalty.
    grad_margin: float = 1.0

    def __post_init__(self) -> None:
        if isinstance(self.train_sampler, dict):
            self.train_sampler = SamplerSpec(**self.train_sampler)
        if self.num_counter_examples < 1:
            raise ValueError(f"num_counter_examples must be >= 1, got {self.num_counter_examples}")
        if self.grad_penalty_weight < 0 or self.grad_margin < 0:
            raise ValueError(
                f"grad_penalty_weight and grad_margin must be >= 0, got {self.grad_penalty_weight}, {self.grad_margin}"
            )


@dataclass
class RvSConfig:
    # Atoms of the categorical p(G | s) over the normalised return range [-1, 1].
    num_atoms: int = 101
    # Hidden width and depth of the explicit networks (the paper's RvS uses 2048x2).
    width: int = 256
    depth: int = 2
    # Hand-set target return for rvs-target, in raw return units (None: the dataset's best return).
    target_return: float | None = None

    def __post_init__(self) -> None:
        if self.num_atoms < 2:
            raise ValueError(f"num_atoms must be >= 2, got {self.num_atoms}")
        if self.width < 1 or self.depth < 1:
            raise ValueError(f"width and depth must be >= 1, got {self.width}, {self.depth}")


@dataclass
class TrainConfig:
    # Which algorithm to train: irvs, ibc, bc, rvs or rvs-target.
    algo: Algorithm = "irvs"
    # Minari dataset id (local store), a Minari dataset folder, or a D4RL-style HDF5 file.
    dataset: str = ""
    # Seed for parameters, batches and Langevin noise.
    seed: int = 0
    # Steps between metric lines (JSON lines in RUN/metrics.jsonl).
    log_every: int = 50
    # Steps between checkpoints (the final step is always saved).
    checkpoint_every: int = 500
    # Torch intra-op threads (0: torch's default).
    threads: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    ebm: EBMConfig = field(default_factory=EBMConfig)
    rvs: RvSConfig = field(default_factory=RvSConfig)
    # Sampler defaults recorded for inference (eval and the exported model card). The cpu preset halves the
    # paper's 100 steps and uses 32 chains so that batched evaluation stays affordable on a small CPU.
    inference: SamplerSpec = field(default_factory=lambda: SamplerSpec(steps=50, num_samples=32))

    def __post_init__(self) -> None:
        if self.algo not in ALGORITHMS:
            raise ValueError(f"algo must be one of {', '.join(ALGORITHMS)}, got {self.algo!r}")
        if self.log_every < 1 or self.checkpoint_every < 1:
            raise ValueError(
                f"log_every and checkpoint_every must be >= 1, got {self.log_every}, {self.checkpoint_every}"
            )

    @property
    def uses_return(self) -> bool:
        return self.algo in ("irvs", "rvs", "rvs-target")

    @property
    def is_energy_model(self) -> bool:
        return self.algo in ("irvs", "ibc")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def save(self, path: Path) -> None:
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> TrainConfig:
        return _build(cls, raw, "config")

    @classmethod
    def load(cls, path: Path) -> TrainConfig:
        try:
            raw = json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"config file {path} does not exist") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"config file {path} is not valid JSON: {exc}") from None
        return cls.from_dict(raw)


def _build(cls: type, raw: dict[str, Any], where: str) -> Any:
    """Build a (nested) config dataclass from a dict, refusing unknown keys by name."""
    if not isinstance(raw, dict):
        raise ValueError(f"{where} must be a JSON object, got {type(raw).__name__}")
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise ValueError(
            f"unknown key(s) in {where}: {', '.join(unknown)}; known: {', '.join(sorted(known))}"
        )
    kwargs: dict[str, Any] = {}
    for name, value in raw.items():
        default = (
            known[name].default_factory if known[name].default_factory is not dataclasses.MISSING else None
        )
        template = default() if default is not None else None
        if dataclasses.is_dataclass(template) and isinstance(value, dict):
            kwargs[name] = _build(type(template), value, f"{where}.{name}")
        else:
            kwargs[name] = value
    return cls(**kwargs)


def merge(base: TrainConfig, overrides: dict[str, Any]) -> TrainConfig:
    """Overlay a (possibly partial, nested) dict on a config."""
    raw = base.to_dict()
    _deep_update(raw, overrides)
    return TrainConfig.from_dict(raw)


def _deep_update(target: dict[str, Any], update: dict[str, Any]) -> None:
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(target.get(key), dict):
            _deep_update(target[key], value)
        else:
            target[key] = value


def preset(name: str) -> TrainConfig:
    """A named preset: ``cpu`` (default here) or ``paper`` (the appendix tables)."""
    if name == "cpu":
        return TrainConfig()
    if name == "paper":
        return TrainConfig(
            network=NetworkConfig(width=512, depth=8, spectral_norm=True),
            optim=OptimConfig(lr=1e-3, lr_decay=0.99, lr_decay_steps=100, batch_size=512, steps=100_000),
            ebm=EBMConfig(num_counter_examples=8, train_sampler=SamplerSpec(steps=100)),
            rvs=RvSConfig(num_atoms=101, width=2048, depth=2),
            inference=SamplerSpec(steps=100, num_samples=64),
        )
    raise ValueError(f"unknown preset {name!r}; choose 'cpu' or 'paper'")
