"""The robotic protocol's configuration: the methods, the environment-seed ranges, the datasets and every setting
of a run (`RoboticConfig`). Imports no torch, so a configuration can be built and checked without a model."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from service.protocol.sampler import SamplerSpec
from trainer.config import (
    DataConfig,
    EBMConfig,
    NetworkConfig,
    OptimConfig,
    RvSConfig,
    TrainConfig,
    merge,
)

# Per kind of dataset: bump when a generator changes what it writes, so cached datasets of that kind are made
# again (kitchen 5, ids -v3: the microwave's grip point slides along its handle bar to the hand's height; 4: the
# Markov controller, other objects worked; 3: partial and mixed replace target tasks by other objects).
DATA_VERSION = {"pointmaze": 2, "kitchen": 5}

PROJECT_ALGOS = ("irvs", "ibc", "bc", "rvs")
D3RLPY_ALGOS = ("iql", "td3bc", "cql")
LABELS = {
    "irvs": "IRvS",
    "ibc": "IBC",
    "bc": "BC",
    "rvs": "RvS",
    "iql": "IQL (d3rlpy)",
    "td3bc": "TD3+BC (d3rlpy)",
    "cql": "CQL (d3rlpy)",
}
# Environment seeds: test episodes of training seed s are TEST_SEED_BASE + 1000 s + i; selection episodes are
# SELECTION_SEED_BASE + i; the two ranges never meet (and neither meets the data's seeds, 0 .. episodes).
TEST_SEED_BASE = 100_000
SELECTION_SEED_BASE = 900_000
# The ablation's results file (beside results.json) and the datasets it runs on unless told otherwise
# (`trainer.experiments.robotic.ablation`; here so the command line reads them without torch).
ABLATION_FILE = "ablation.json"
ABLATION_DATASETS = ("pointmaze-umaze-mixed",)
# How eta_inv can be picked from its selection returns (`RoboticConfig.selection_rule`, `pick_eta`).
SELECTION_RULES = ("best", "one_se")


def check_selection_rule(rule: str) -> None:
    if rule not in SELECTION_RULES:
        raise ValueError(f"selection_rule must be one of {', '.join(SELECTION_RULES)}, got {rule!r}")


class NotCached(LookupError):
    """A fit or an evaluation that a cached-only run would have to compute."""


@dataclass
class DatasetSpec:
    # Short name used in the tables and folder names.
    name: str
    # "kitchen" or "pointmaze".
    kind: str
    # Variant (kitchen: complete/partial/mixed; pointmaze: expert/noisy/mixed).
    variant: str
    # Episodes to generate.
    episodes: int
    # PointMaze layout (umaze/medium); ignored for the kitchen.
    maze: str = "umaze"


@dataclass
class RoboticConfig:
    datasets: list[DatasetSpec] = field(
        default_factory=lambda: [
            DatasetSpec("pointmaze-umaze-mixed", "pointmaze", "mixed", 300),
            DatasetSpec("pointmaze-medium-mixed", "pointmaze", "mixed", 300, maze="medium"),
            # D4RL's kitchen-partial and kitchen-mixed hold about 600 demonstrations each.
            DatasetSpec("kitchen-partial", "kitchen", "partial", 600),
            DatasetSpec("kitchen-mixed", "kitchen", "mixed", 600),
        ]
    )
    algos: tuple[str, ...] = PROJECT_ALGOS + D3RLPY_ALGOS
    # Training seeds whose models are tested.
    seeds: tuple[int, ...] = (0, 1, 2)
    # The training seed of the selection runs (never tested).
    selection_seed: int = 100
    # Training budget of every run: CPU seconds of process time on one torch thread (data loading excluded).
    cpu_seconds: float = 120.0
    # Fractions of the budget at which a model is also saved and scored (the learning curve).
    curve_fractions: tuple[float, ...] = (0.25, 0.5)
    # Test episodes per training seed (final models) and per curve point. The curve's earlier points take 5
    # episodes (15 over the 3 seeds): at 10 they cost 9% of the whole run's CPU time, and they back no claim.
    test_episodes: int = 50
    curve_episodes: int = 5
    # Selection episodes per candidate setting.
    selection_episodes: int = 20
    # eta_inv candidates per return-conditioned method, picked on the selection seed and episodes; each grid is
    # listed from the least tilt up (`selection_rule` reads that order).
    eta_grid: dict[str, tuple[float, ...]] = field(
        default_factory=lambda: {"irvs": (0.0, 1.0, 3.0, 10.0), "rvs": (1.0, 10.0, 100.0)}
    )
    # How eta_inv is picked from the selection returns: "best" (the highest mean return) or "one_se" (the least
    # tilt whose mean is within one standard error, over the selection episodes, of the highest). A 20-episode
    # mean of kitchen tasks has an SE of about 0.1 task, as large as the differences between tilts (kitchen-mixed's
    # selection seed in the first complete run: 0.45 / 0.35 / 0.20 / 0.55 tasks at eta_inv 0 / 1 / 3 / 10, each
    # ± 0.09-0.11), so "best" picks noise there; "one_se" takes more tilt only where the selection episodes show
    # it pays.
    selection_rule: str = "one_se"
    # Seeded controller-check episodes (seeds 0 .. n-1).
    controller_episodes: int = 50
    # d3rlpy batch size (its default).
    d3rlpy_batch_size: int = 256
    # Runs trained and scored at once, one process each (every run has its own CPU-second budget on one thread,
    # so this changes the wall time only).
    jobs: int = 1
    # Train and roll out nothing: report only the cells whose fits and evaluations are already cached (the page
    # lists the missing ones).
    cached_only: bool = False
    # Shared settings of the project's methods (algo, dataset and seed are filled in per run; optim.steps is
    # only a cap: the CPU budget ends a run).
    train: TrainConfig = field(
        default_factory=lambda: TrainConfig(
            data=DataConfig(return_definition="average"),
            network=NetworkConfig(width=128, depth=2),
            # The learning rate falls as half a cosine over each run's CPU-second budget (not x0.99 every 100
            # steps, which anneals a fast method to nothing early). Measured on the selection seeds 100 and 101
            # for every project method (docs/results/robotic/settings.json): within a standard error for IRvS,
            # IBC and RvS on both datasets; BC 2.45 against 1.48 tasks on kitchen-partial, 153.8 against 192.3 on
            # pointmaze-umaze-mixed. The observation std floor (0.01) changed nothing on PointMaze and cost BC
            # on the kitchen (1.85 against 2.45), so the protocol keeps the data's std.
            optim=OptimConfig(batch_size=128, steps=10_000_000, lr_schedule="cosine"),
            ebm=EBMConfig(num_counter_examples=8, train_sampler=SamplerSpec(steps=10)),
            rvs=RvSConfig(width=256, depth=2),
            inference=SamplerSpec(steps=20, num_samples=32),
            log_every=50,
            checkpoint_every=10_000_000,
            threads=1,
            # The budget is CPU seconds on one thread: a GPU would make the comparison meaningless.
            device="cpu",
        )
    )

    # Per-method overrides of `train` (nested dicts, as `trainer.config.merge` takes them): settings one method
    # was measured to need (docs/results/robotic.md, ablation), which the other methods keep at `train`'s.
    method_train: dict[str, dict[str, Any]] = field(
        default_factory=lambda: {
            # The return-conditioned methods scale G between its 2nd and 98th percentiles: on the kitchen data the
            # average return-to-go peaks where a task completes near an episode's end (up to 1.0 against a typical
            # 0.004-0.014), so min-max scaling put 99.8% of G within 0.1 of -1 and every counter-example with
            # another G was told apart by G alone. On PointMaze both scalings give the same G.
            **{algo: {"data": {"return_scaling": "percentile"}} for algo in ("irvs", "rvs")},
            # IRvS draws its counter-examples from 3-step Langevin chains (the shared: 10): at the CPU budget
            # its steps are the limit. On pointmaze-medium-mixed's selection-only seeds 100-103 the protocol's
            # settings scored 138.8 / 280.3 / 48.6 / 151.4 and 3-step chains 377.8 / 250.7 / 278.7 / 323.2 at
            # about 2.2x the steps (seed 100 at 4x the budget: 462.8; the failing seeds' episodes end pinned
            # short of the goal); on pointmaze-umaze-mixed 241.8 against 244.2 (docs/results/robotic/
            # ablation-pointmaze-medium.json, ablation.json). IBC keeps the shared chains until it is measured.
            "irvs": {
                "data": {"return_scaling": "percentile"},
                "ebm": {"train_sampler": {"steps": 3}},
            },
        }
    )

    # Per-method inference settings (SamplerSpec fields) over the run's own `train.inference`, at every
    # evaluation (selection and test) and in the exported kitchen card. Inference does not change a fit, so these
    # leave the cached runs alone. IRvS draws the paper's 64 chains: its argmin of E - eta_inv * G ranks chains
    # over (a, G), and on kitchen-mixed (3 selection-only training seeds x 20 selection episodes, eta_inv 3) 64
    # chains scored 0.42 tasks per episode (0.47 with 50 steps) against 0.35 with 32; 50 steps with 32 chains
    # scored 0.37. IBC with 64 chains x 50 steps scored as with 32 x 20 (0.32 both), so it keeps the shared ones.
    method_inference: dict[str, dict[str, Any]] = field(default_factory=lambda: {"irvs": {"num_samples": 64}})

    # Per-dataset-kind overrides ("kitchen", "pointmaze") of a method's settings, over `method_train`: a setting
    # one method was measured to need on one kind of task, e.g. how G is defined where the reward is a count of
    # tasks done.
    kind_train: dict[str, dict[str, dict[str, Any]]] = field(
        default_factory=lambda: {
            # On the kitchen (9-D actions and G) 3-step chains barely leave their uniform starts: on kitchen-partial
            # v3 (selection seed 100, 120 CPU s) the positive had the lowest energy of the 9 in 99% of the batch
            # (InfoNCE 0.03-0.04, every schedule row), and two long 256x4 runs with them completed 0 tasks on
            # 20 selection episodes at 27k-32k steps, with or without 4 counter-examples at the positive's G;
            # 10-step chains: InfoNCE 0.75-1.1, 0.75 tasks at 12.6k steps, and the committed v2 model's 1.85
            # (docs/results/kitchen-model.md). At 120 CPU s the two are within a standard error (0.20 and 0.35).
            "kitchen": {"irvs": {"ebm": {"train_sampler": {"steps": 10}}}},
        }
    )

    def __post_init__(self) -> None:
        check_selection_rule(self.selection_rule)

    def inference_for(self, algo: str) -> dict[str, Any] | None:
        """The method's inference overrides for `evaluate_cached` (None: the run's own settings)."""
        return dict(self.method_inference.get(algo, {})) or None

    def shared_config(self, algo: str, dataset: Path, seed: int) -> TrainConfig:
        """`train` for one run, without the method's own overrides."""
        return merge(self.train, {"algo": algo, "dataset": str(dataset), "seed": seed})

    def train_config(self, algo: str, dataset: Path, seed: int, kind: str | None = None) -> TrainConfig:
        """One run's settings: `train`, the method's own (`method_train`), then those of the dataset's `kind`."""
        config = merge(self.shared_config(algo, dataset, seed), self.method_train.get(algo, {}))
        return merge(config, self.kind_train.get(kind or "", {}).get(algo, {}))

    def kind_of(self, name: str) -> str | None:
        """The kind of the dataset named `name` (None: not one of `datasets`)."""
        return next((spec.kind for spec in self.datasets if spec.name == name), None)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["train"] = self.train.to_dict()
        return out
