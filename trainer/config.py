"""Typed training configuration. Imports no torch, so a config can be checked without building a model.

Presets:
    ``paper``  the values of the IRvS paper's appendix tables (512x8 energy net, 100 Langevin steps, batch 512).
    ``cpu``    the default here: the same method sized for a 2-core CPU.
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

from service.protocol.sampler import SamplerSpec
from trainer.schedule import check_schedule

ALGORITHMS = ("irvs", "ibc", "bc", "rvs", "rvs-target")
PRESETS = ("cpu", "paper")
Algorithm = Literal["irvs", "ibc", "bc", "rvs", "rvs-target"]
ReturnDefinition = Literal["average", "cumulative"]
ReturnScaling = Literal["minmax", "percentile"]
PenaltyCoords = Literal["action", "all"]
PenaltySamples = Literal["negatives", "all"]
Activation = Literal["relu", "silu"]
ACTIVATIONS: tuple[str, ...] = get_args(Activation)
# How pages name them.
ACTIVATION_LABELS = {"relu": "ReLU", "silu": "SiLU"}


def check_activation(name: str) -> None:
    """Refuse an energy-net nonlinearity that is not one of `ACTIVATIONS`."""
    if name not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, got {name!r}")


# The exponential tilt each algorithm samples with unless a config says otherwise. RvS's tilt sits on a 101-atom
# categorical log p(G | s), whose log-probabilities span tens of nats, so it needs the paper's eta_inv = 10 to move
# G^ at all; the energy models' tilt is added to an energy of order 1 and is chosen per dataset (experiments select
# it on separate seeds and episodes). The one definition: `TrainConfig(algo=...)`, `merge` and every experiment
# read it from here.
DEFAULT_ETA_INV: dict[str, float] = {"rvs": 10.0}

# `device`: auto (a CUDA GPU when torch finds one, else the CPU), cpu, cuda (under torchrun: each rank's
# LOCAL_RANK GPU) or cuda:N. trainer.device resolves it; a run's config.json records what it resolved to.
DEVICE_PATTERN = re.compile(r"auto|cpu|cuda(:\d+)?")
# Keys that say where a run computed, not what it is: a checkpoint resumes on any device, and cached runs
# (trainer.experiments.core) are keyed and compared without them.
PLACEMENT_KEYS = ("device", "device_name")


# Fields added after cached runs were keyed by their whole config, with the value every run before them had: at
# that value they drop out of keys and comparisons, so those runs' caches are still found.
LATER_FIELDS: dict[tuple[str, str], Any] = {("network", "activation"): "relu"}


def without_later_defaults(raw: dict[str, Any]) -> dict[str, Any]:
    """A config dict without the `LATER_FIELDS` that hold their old value, for keying runs."""
    out = dict(raw)
    for (section, name), old in LATER_FIELDS.items():
        if isinstance(out.get(section), dict) and out[section].get(name, old) == old:
            out[section] = {k: v for k, v in out[section].items() if k != name}
    return out


def without_placement(raw: dict[str, Any]) -> dict[str, Any]:
    """A config dict without `PLACEMENT_KEYS` (and `LATER_FIELDS` at their old value), for comparing and keying
    runs."""
    return {k: v for k, v in without_later_defaults(raw).items() if k not in PLACEMENT_KEYS}


def default_eta_inv(algo: str) -> float:
    """The tilt `algo` samples with by default (RvS: 10, the paper's; every other algorithm: 1)."""
    return DEFAULT_ETA_INV.get(algo, 1.0)


@dataclass
class DataConfig:
    # "average": G_t = sum_{t'>=t} r / (H_max - t) as in RvS; "cumulative": G_t = sum_{t'>=t} r.
    return_definition: ReturnDefinition = "average"
    # H_max for the average definition; None takes the longest episode in the dataset.
    max_episode_steps: int | None = None
    # Fraction of episodes held out for validation loss (0 disables it).
    validation_fraction: float = 0.0
    # How returns map to the normalised [-1, 1] the models see (recorded in the model card):
    #   "minmax":     the dataset's min and max map to -1 and 1 (an outlier squeezes the rest to one end);
    #   "percentile": the `return_percentiles` (low, high) percentiles map to -1 and 1, returns beyond are clipped
    #                 (robust to a few outlying returns; the model card records the resulting range).
    return_scaling: ReturnScaling = "minmax"
    # Percentiles of the "percentile" scaling.
    return_percentiles: list[float] = field(default_factory=lambda: [2.0, 98.0])
    # Observations are standardised by max(std, obs_std_floor) per coordinate (raw units; 0: the data's std),
    # so a coordinate nearly constant in the data does not blow a small deviation up to thousands of std.
    obs_std_floor: float = 0.0

    def __post_init__(self) -> None:
        if self.return_definition not in ("average", "cumulative"):
            raise ValueError(
                f"return_definition must be 'average' or 'cumulative', got {self.return_definition!r}"
            )
        if self.max_episode_steps is not None and self.max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {self.max_episode_steps}")
        if self.obs_std_floor < 0:
            raise ValueError(f"obs_std_floor must be >= 0, got {self.obs_std_floor}")
        if not 0.0 <= self.validation_fraction < 1.0:
            raise ValueError(f"validation_fraction must be in [0, 1), got {self.validation_fraction}")
        if self.return_scaling not in ("minmax", "percentile"):
            raise ValueError(f"return_scaling must be 'minmax' or 'percentile', got {self.return_scaling!r}")
        if len(self.return_percentiles) != 2:
            raise ValueError(
                f"return_percentiles must be two numbers (low, high), got {self.return_percentiles}"
            )
        # A list (JSON's type), so a config read back from a file or a model card compares equal.
        self.return_percentiles = [float(v) for v in self.return_percentiles]
        low, high = self.return_percentiles
        if not 0.0 <= low < high <= 100.0:
            raise ValueError(
                f"return_percentiles must satisfy 0 <= low < high <= 100, got {self.return_percentiles}"
            )


@dataclass
class NetworkConfig:
    # Hidden width of every dense layer.
    width: int = 128
    # Number of width x width dense layers after the input projection (even: they pair into residual blocks).
    depth: int = 2
    # Spectral normalisation on every dense layer (the paper's layer type, for its 512x8 net). Off by default: on a
    # shallow net it caps ||dE/dy|| near 1 and flattens E over G (docs/results/navigation.md, ablation).
    spectral_norm: bool = False
    # The energy net's nonlinearity: "relu", the paper's (E piecewise linear in (a, G)), or "silu" (E smooth,
    # curved minima). The explicit models' MLPs are ReLU either way.
    activation: Activation = "relu"

    def __post_init__(self) -> None:
        check_activation(self.activation)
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
    # How the learning rate moves over the run's budget (trainer.schedule): "step" (x lr_decay every
    # lr_decay_steps steps, the paper's), "cosine" (half a cosine from lr to 0 over the budget: optim.steps, or
    # the CPU seconds of a budgeted experiment) or "constant".
    lr_schedule: str = "step"
    # "step": multiply the learning rate by this factor every `lr_decay_steps` steps.
    lr_decay: float = 0.99
    # "step": steps between learning-rate decays.
    lr_decay_steps: int = 100
    # Transitions per gradient step.
    batch_size: int = 128
    # Gradient steps in a run.
    steps: int = 3000
    # Clip the global gradient norm (None: no clipping).
    grad_clip: float | None = None
    # Decay of an exponential moving average of the weights, updated after every step; checkpoints then save the
    # average as the model that evaluation and export use (None: the last step's weights). An energy model
    # trained on its own Langevin counter-examples moves between good and poor fits from one few hundred steps
    # to the next, so its last iterate is a draw; the average is the middle of where it moved.
    ema_decay: float | None = None

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        check_schedule(self.lr_schedule)
        if not 0 < self.lr_decay <= 1:
            raise ValueError(f"lr_decay must be in (0, 1], got {self.lr_decay}")
        if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in (0, 1) or null, got {self.ema_decay}")
        if self.lr_decay_steps < 1 or self.batch_size < 1 or self.steps < 0:
            raise ValueError(
                f"lr_decay_steps and batch_size must be >= 1 and steps >= 0, got "
                f"{self.lr_decay_steps}, {self.batch_size}, {self.steps}"
            )


@dataclass
class EBMConfig:
    # Counter-examples per positive in the InfoNCE loss.
    num_counter_examples: int = 8
    # Of those, how many keep the positive's G and move only the action (IRvS; IBC has no G). The others move
    # (a, G) jointly from uniform starts: those teach p(a, G | s), but most of them are told apart from the
    # positive by G alone, so the conditional ones are what teach E's shape over actions at the data's G.
    conditional_counter_examples: int = 0
    # Langevin schedule used to draw counter-examples during training (eta_inv is ignored there: always 0).
    train_sampler: SamplerSpec = field(default_factory=lambda: SamplerSpec(steps=10))
    # Weight of the gradient penalty mean(max(0, ||dE/dy||_inf - margin)^2) (0: off, the default here: a sampler
    # that clips its update direction is stable without it, and the penalty caps how sharp E can get).
    grad_penalty_weight: float = 0.0
    # Margin of the gradient penalty.
    grad_margin: float = 1.0
    # Which coordinates of y = (a, G) the penalty's norm covers: "action" (as IBC; dE/dG stays free, so the tilt
    # does not override the likelihood of G) or "all" (the norm over a and G: pins dE/dG near the margin).
    grad_penalty_coords: PenaltyCoords = "action"
    # Where the penalty is taken: "all" (the positive and the counter-examples, as IBC) or "negatives" only.
    grad_penalty_samples: PenaltySamples = "all"
    # 0: the counter-examples are the Langevin chains' ends (the paper's). Above 0: the chains' ends only centre a
    # proposal q(y | s) = u * uniform(box) + (1 - u) * mean_m N(y; end_m, scale^2 I), the counter-examples are
    # `proposal_samples` draws from q, and every logit gets -log q(y) (ranking NCE): the loss's optimum is then
    # E = -log p(y | s) + c(s) whatever q is. Chains that end at the modes (the schedule's step size falls to 1e-5, so
    # its noise does too) make plain InfoNCE push E up at the mode and down at the noisy positive beside it, which
    # flattens E around the data (measured on kitchen complete, 128x2: the data's action sits 1.1 nats above the
    # sampler's pick with plain InfoNCE at 120k steps, where the data's noise in 10 coordinates puts it about 5
    # above; 6.9 with this at 40k steps, and the action MSE falls from 0.026 to 0.019, yet its rollouts complete
    # 0.90 tasks per episode against plain InfoNCE's 1.38: off by default).
    proposal_scale: float = 0.0
    proposal_samples: int = 32
    proposal_uniform: float = 0.2

    def __post_init__(self) -> None:
        if isinstance(self.train_sampler, dict):
            self.train_sampler = SamplerSpec(**self.train_sampler)
        if self.num_counter_examples < 1:
            raise ValueError(f"num_counter_examples must be >= 1, got {self.num_counter_examples}")
        if not 0 <= self.conditional_counter_examples <= self.num_counter_examples:
            raise ValueError(
                f"conditional_counter_examples must be in [0, num_counter_examples = {self.num_counter_examples}], "
                f"got {self.conditional_counter_examples}"
            )
        if self.grad_penalty_coords not in ("action", "all"):
            raise ValueError(
                f"grad_penalty_coords must be 'action' or 'all', got {self.grad_penalty_coords!r}"
            )
        if self.grad_penalty_samples not in ("negatives", "all"):
            raise ValueError(
                f"grad_penalty_samples must be 'negatives' or 'all', got {self.grad_penalty_samples!r}"
            )
        if self.grad_penalty_weight < 0 or self.grad_margin < 0:
            raise ValueError(
                f"grad_penalty_weight and grad_margin must be >= 0, got {self.grad_penalty_weight}, {self.grad_margin}"
            )
        if self.proposal_scale < 0 or self.proposal_samples < 1 or not 0 < self.proposal_uniform <= 1:
            raise ValueError(
                "proposal_scale must be >= 0, proposal_samples >= 1 and proposal_uniform in (0, 1], got "
                f"{self.proposal_scale}, {self.proposal_samples}, {self.proposal_uniform}"
            )
        if self.proposal_scale and self.conditional_counter_examples:
            raise ValueError("conditional_counter_examples and proposal_scale > 0 do not combine: choose one")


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
    # Torch intra-op threads (0: trainer.threads.default_threads, chosen for network.width and the usable CPUs).
    threads: int = 0
    # Where to train: auto, cpu, cuda or cuda:N (see DEVICE_PATTERN). trainer fit saves the device it resolved to.
    device: str = "auto"
    # Written by trainer fit: the name of that device (the GPU's, or the CPU's model name); ignored as input.
    device_name: str = ""
    data: DataConfig = field(default_factory=DataConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    ebm: EBMConfig = field(default_factory=EBMConfig)
    rvs: RvSConfig = field(default_factory=RvSConfig)
    # Sampler defaults recorded for inference (eval and the exported model card); None: 50 steps x 32 chains with
    # the algorithm's default tilt (`default_eta_inv`). 50 steps and 32 chains, not the paper's 100 x 64: on the
    # navigation task 50x32 -> 100x256 chains changed success by < 0.03, and batched evaluation stays affordable.
    inference: SamplerSpec | None = None

    def __post_init__(self) -> None:
        if self.algo not in ALGORITHMS:
            raise ValueError(f"algo must be one of {', '.join(ALGORITHMS)}, got {self.algo!r}")
        if isinstance(self.inference, dict):
            self.inference = SamplerSpec(**self.inference)
        if self.inference is None:
            self.inference = SamplerSpec(steps=50, num_samples=32, eta_inv=default_eta_inv(self.algo))
        if not isinstance(self.device, str) or not DEVICE_PATTERN.fullmatch(self.device):
            raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {self.device!r}")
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
        return cls.from_dict(read_config_file(path))


def read_config_file(path: Path) -> dict[str, Any]:
    """A config file's JSON (a whole config or partial overrides), with one sentence for a missing or bad file."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"config file {path} does not exist") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"config file {path} is not valid JSON: {exc}") from None


# Nested config fields whose default is None (filled in __post_init__): the type a dict value is built into.
_OPTIONAL_NESTED: dict[str, type] = {"inference": SamplerSpec}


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
        if template is None and name in _OPTIONAL_NESTED:
            template = _OPTIONAL_NESTED[name]()
        if dataclasses.is_dataclass(template) and isinstance(value, dict):
            kwargs[name] = _build(type(template), value, f"{where}.{name}")
        else:
            kwargs[name] = value
    return cls(**kwargs)


def merge(base: TrainConfig, overrides: dict[str, Any]) -> TrainConfig:
    """Overlay a (possibly partial, nested) dict on a config; a new copy (the base is not changed).

    When the overrides change the algorithm and leave `inference.eta_inv` alone, a base still at the old
    algorithm's default tilt moves to the new one's (`default_eta_inv`), so `merge(preset("cpu"), {"algo": "rvs"})`
    samples RvS with eta_inv = 10 as `TrainConfig(algo="rvs")` does."""
    raw = base.to_dict()
    new_algo = overrides.get("algo", base.algo)
    inference = overrides.get("inference")
    if (
        new_algo != base.algo
        and not (isinstance(inference, dict) and "eta_inv" in inference)
        and base.inference is not None
        and base.inference.eta_inv == default_eta_inv(base.algo)
    ):
        raw["inference"]["eta_inv"] = default_eta_inv(new_algo)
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
        # The defaults of the dataclasses above, written out with the reason for each value.
        return TrainConfig(
            network=NetworkConfig(
                # 128x2: the size at which every ablation of docs/results/navigation.md was measured; 2 CPU
                # cores train it at ~15 steps/s with 10-step chains.
                width=128,
                depth=2,
                # No spectral norm on a 2-layer net: it caps ||dE/dy|| near 1 and E moves < 1 over the whole G
                # range, so the tilt has nothing to act on (navigation ablation: spectral norm loses).
                spectral_norm=False,
            ),
            # Batch 128 and 3000 steps: the README's didactic fit finishes in a few minutes on one core; the
            # navigation runs train 3200 (success spread 0.1-0.53 over seeds at 800 steps, 0.63-0.86 at 3200 on
            # the hardest setting, D = 2). A faster decay (x0.95) scored 0.787 against 0.807 (navigation ablation).
            optim=OptimConfig(lr=1e-3, lr_decay=0.99, lr_decay_steps=100, batch_size=128, steps=3000),
            ebm=EBMConfig(
                # 8 counter-examples from 10-step chains: the chains are the cost of a step, and 20-step chains
                # scored 0.353 against 0.507 at 1.7x the CPU seconds (navigation ablation).
                num_counter_examples=8,
                train_sampler=SamplerSpec(steps=10),
                # No gradient penalty: the sampler clips its update direction, so it is stable without one, and
                # a penalty over G pins dE/dG near its margin (navigation ablation).
                grad_penalty_weight=0.0,
            ),
        )
    if name == "paper":
        return TrainConfig(
            # The paper's 512x8 residual energy net keeps spectral norm: at depth 8 the products of unnormalised
            # layers grow steep enough without it to make 100-step chains unstable, and the paper trains with it.
            network=NetworkConfig(width=512, depth=8, spectral_norm=True),
            # The appendix's optimiser: Adam 1e-3 decayed x0.99 every 100 steps, batch 512, 100k steps.
            optim=OptimConfig(lr=1e-3, lr_decay=0.99, lr_decay_steps=100, batch_size=512, steps=100_000),
            # 8 counter-examples from 100-step chains, and IBC's gradient penalty (action coordinates, positives
            # and counter-examples, margin 1), which the paper inherits from IBC.
            ebm=EBMConfig(
                num_counter_examples=8,
                train_sampler=SamplerSpec(steps=100),
                grad_penalty_weight=1.0,
                grad_margin=1.0,
                grad_penalty_coords="action",
                grad_penalty_samples="all",
            ),
            # The paper's RvS networks are 2048x2 over a 101-atom return distribution.
            rvs=RvSConfig(num_atoms=101, width=2048, depth=2),
            # The paper's 100 Langevin steps, 64 chains.
            inference=SamplerSpec(steps=100, num_samples=64),
        )
    raise ValueError(f"unknown preset {name!r}; choose 'cpu' or 'paper'")
