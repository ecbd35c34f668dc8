"""The navigation experiments' configuration: the methods, the experiments, the episode-seed ranges,
`NavigationConfig` (and its --quick variant) and each run's training config. Imports no torch."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from trainer.config import TrainConfig, default_eta_inv, merge, preset
from trainer.datagen.leftmost import DEFAULT_NOISE

ALGOS = ("irvs", "rvs", "bc")
EXPERIMENTS = ("delta", "dim", "radius")
# `--experiments ablation` runs the defaults' ablation (its own results file, ablation.json).
ABLATION = "ablation"
LABELS = {"irvs": "IRvS", "rvs": f"RvS (eta_inv={default_eta_inv('rvs'):g})", "bc": "BC"}
# Episode seeds: test episodes and selection episodes never overlap (and neither overlaps the data's rng).
TEST_EPISODE_SEED = 1_000_000
SELECTION_EPISODE_SEED = 2_000_000


@dataclass
class NavigationConfig:
    # Demonstrations (behaviour episodes) per dataset, as the paper.
    size: int = 100_000
    # Relative behaviour noise of the data-collecting policy.
    noise: float = DEFAULT_NOISE
    # Training seeds of the reported runs (mean +- std over them).
    seeds: tuple[int, ...] = (0, 1, 2)
    # Training seed of the IRvS run that chooses eta_inv; None chooses on the first reported seed's run (still on
    # separate selection episodes, never the test episodes).
    selection_seed: int | None = 100
    # Test episodes per (setting, algorithm, seed).
    test_episodes: int = 1000
    # Episodes per eta_inv candidate when choosing it.
    selection_episodes: int = 300
    # IRvS eta_inv candidates (0 and values below 1 included: the tilt must earn its place); the explicit RvS
    # tilt is the paper's 10 (`trainer.config.default_eta_inv`).
    eta_grid: tuple[float, ...] = (0.0, 0.3, 1.0, 3.0, 10.0)
    # Which experiments to run; each writes its own results file, and the doc shows every file present.
    experiments: tuple[str, ...] = ("delta", "dim", "radius")
    # The three experiments: delta at D=2, D with independent goals, test radius at D=2 (models of D=2).
    deltas: tuple[float, ...] = (1e-1, 1e-2, 1e-3, 1e-4)
    dims: tuple[int, ...] = (1, 2, 4, 8, 16)
    radii: tuple[float, ...] = (0.1, 0.2, 0.4, 0.7, 1.0)
    # Gradient steps and batch of every method (the same training samples for all; 3200 steps: at 800 IRvS's
    # success spread 0.1-0.53 over seeds, at 3200 0.83-0.84).
    steps: int = 3200
    batch_size: int = 128
    # Energy-model settings changed from the cpu preset (the ablation's rows; empty for the reported runs).
    ebm_overrides: dict[str, Any] = field(default_factory=dict)
    network_overrides: dict[str, Any] = field(default_factory=dict)
    optim_overrides: dict[str, Any] = field(default_factory=dict)
    # Training processes at a time (each with one torch thread).
    jobs: int = 2
    # Trajectory figure (paper Figure 4b): delta and number of start states.
    trajectory_delta: float = 1e-4
    trajectory_starts: int = 12
    algos: tuple[str, ...] = ALGOS

    def __post_init__(self) -> None:
        unknown = sorted(set(self.experiments) - set(EXPERIMENTS) - {ABLATION})
        if unknown:
            raise ValueError(f"unknown experiment(s) {unknown}; choose from {list(EXPERIMENTS)}")
        unknown = sorted(set(self.algos) - set(ALGOS))
        if unknown:
            raise ValueError(f"unknown algorithm(s) {unknown}; choose from {list(ALGOS)}")
        if not self.seeds:
            raise ValueError("seeds must name at least one training seed")
        if self.test_episodes < 1 or self.selection_episodes < 1 or self.size < 1:
            raise ValueError(
                f"size, test_episodes and selection_episodes must be >= 1, got {self.size}, "
                f"{self.test_episodes}, {self.selection_episodes}"
            )


def quick_config() -> NavigationConfig:
    """The --quick variant: one seed (eta_inv chosen on separate episodes of that run), 300 test episodes, and the
    settings that show each experiment's shape within 15 minutes on two cores. Its runs are the full protocol's
    seed-0 runs (same training configs), so a full run after it reuses them.

    * delta 1e-3 is left out: like 1e-4 the goals cannot be told apart from the state there (both are the
      near-discontinuity regime the paper's 35-65% claim is about), and each setting costs one IRvS training.
    * D = 16 is left out: at 3,200 steps of a 128x2 net every method is near 0 there (IRvS 0.08, RvS and BC 0.00
      on one seed), so it decides nothing and costs as much as any other setting.
    * 120 selection episodes per candidate (the full protocol's 300): one standard error is at most 0.046, so the
      smallest difference between candidates that decided a choice on the full protocol (0.11 at D = 2) is 2.4
      of them; at 200 the protocol took 15.4 minutes on two idle cores, selection most of its evaluation."""
    return NavigationConfig(
        seeds=(0,),
        selection_seed=None,
        test_episodes=300,
        selection_episodes=120,
        deltas=(1e-1, 1e-2, 1e-4),
        dims=(1, 2, 4, 8),
    )


def train_config(algo: str, dataset: str, seed: int, config: NavigationConfig) -> TrainConfig:
    """One run's config: the `cpu` preset's values (trainer/config.py says why each is what it is) with the
    task's return definition and a budget equal for every method: the same steps x batch, i.e. the same number of
    training samples (the CPU seconds each method spent are reported beside the results). The explicit models
    keep their own 256x2 MLPs; `ablation` overrides one energy-model setting at a time."""
    base = preset("cpu")
    return merge(
        base,
        {
            "algo": algo,
            "dataset": dataset,
            "seed": seed,
            "threads": 1,
            "log_every": 50,
            "checkpoint_every": 500,
            # G in {0, 1}: whether the episode reached the left-most goal.
            "data": {"return_definition": "cumulative"},
            "optim": {
                "batch_size": config.batch_size,
                "steps": config.steps,
                **(config.optim_overrides if algo == "irvs" else {}),
            },
            "rvs": {"num_atoms": 101, "width": 256, "depth": 2},
            "network": {"width": 256, "depth": 2}
            if algo == "bc"
            else dict(config.network_overrides if algo == "irvs" else {}),
            "ebm": dict(config.ebm_overrides if algo == "irvs" else {}),
        },
    )
