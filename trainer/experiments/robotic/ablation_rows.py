"""The rows of the robotic ablation (`ablation`), as data: what a row changes, its budget, seeds and tilts, and the
sets of rows `trainer reproduce robotic --ablation --ablation-set NAME` runs. No torch here, so the command line
checks a set's name before anything heavy loads."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from trainer.experiments.robotic.configuration import ABLATION_DATASETS, ABLATION_FILE

# The tilt a row is scored at (a row may name others): 3, the protocol's pick for IRvS on PointMaze so far (its
# selection scores at 1, 3 and 10 lay within 7 of each other, at 0 less than half). One tilt keeps a row's
# rollouts (each costs about half of a training budget) affordable on a shared CPU.
ABLATION_ETAS = (3.0,)
# What a set's rows change: the settings every project method shares, or IRvS's own protocol settings (the
# shared ones with `RoboticConfig.method_train`, `kind_train` and `method_inference`).
ABLATION_BASES = ("shared", "protocol")


@dataclass(frozen=True)
class AblationRow:
    # The table's name for the row and what it changes, in words.
    name: str
    what: str
    # Overrides of the set's base settings (nested, as `trainer.config.merge` takes them); empty: the base.
    train: dict[str, Any] = field(default_factory=dict)
    # Inference settings at evaluation only (SamplerSpec fields), over the base's.
    sampler: dict[str, Any] = field(default_factory=dict)
    # The eta_inv values the row is scored at.
    etas: tuple[float, ...] = ABLATION_ETAS
    # The row's budget as a multiple of the protocol's CPU seconds. Above 1 a row asks whether the curve still
    # climbs; the comparison cannot take it (every method there has the same budget).
    budget: float = 1.0
    # Fractions of the row's budget whose saved models are scored too (each one of the protocol's curve
    # fractions, which every fit saves); the end of the run always is.
    fractions: tuple[float, ...] = ()
    # The row's training seeds (None: the set's).
    seeds: tuple[int, ...] | None = None
    # The method the row trains (its base settings are that method's); IRvS unless a row names another.
    algo: str = "irvs"

    def __post_init__(self) -> None:
        if self.budget <= 0:
            raise ValueError(f"row {self.name!r}: budget must be > 0, got {self.budget}")
        if not all(0 < f < 1 for f in self.fractions):
            raise ValueError(
                f"row {self.name!r}: fractions must lie strictly between 0 and 1, got {self.fractions}"
            )


@dataclass(frozen=True)
class AblationSet:
    # What the set asks, in words.
    what: str
    rows: tuple[AblationRow, ...]
    # The datasets it runs on unless told otherwise.
    datasets: tuple[str, ...]
    # Selection-only training seeds (never the tested ones; None: the protocol's selection seed).
    seeds: tuple[int, ...] | None = None
    # What the rows change (one of ABLATION_BASES).
    base: str = "shared"
    # Its JSON, under docs/results/robotic/.
    file: str = ABLATION_FILE
    # Every evaluation keeps its episodes' paths (on PointMaze, where the agent went) and each cell says what its
    # episodes did (`maze_paths.episode_outcomes`).
    paths: bool = False
    # The rows whose paths are drawn, one PNG per row and dataset with a panel per seed (`plot_set_paths`).
    plots: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.base not in ABLATION_BASES:
            raise ValueError(f"base must be one of {', '.join(ABLATION_BASES)}, got {self.base!r}")


# In the order they run (the cheapest and most telling first), so a stopped run has the important rows.
ABLATION_ROWS: tuple[AblationRow, ...] = (
    AblationRow(
        "shared settings",
        "the settings every project method shares (128x2 net, batch 128, 8 counter-examples from 10-step "
        "chains, inference 32 chains x 20 steps, G min-max scaled)",
    ),
    AblationRow(
        "percentile return scaling",
        "G's 2nd and 98th percentiles map to -1 and 1 (the shared settings: min and max), G beyond them clipped",
        train={"data": {"return_scaling": "percentile"}},
    ),
    AblationRow(
        "percentile return scaling, 64 inference chains",
        "G scaled by percentiles (the row above) and 64 inference chains, the paper's count (the shared "
        "settings: 32); same fit as the row above",
        train={"data": {"return_scaling": "percentile"}},
        sampler={"num_samples": 64},
    ),
    AblationRow(
        "3-step counter-example chains",
        "counter-examples from 3-step Langevin chains (cheaper steps: more of them in the budget)",
        train={"ebm": {"train_sampler": {"steps": 3}}},
    ),
    AblationRow(
        "uniform counter-examples",
        "32 counter-examples drawn uniformly in the box, no Langevin (IBC's derivative-free counter-examples)",
        train={"ebm": {"num_counter_examples": 32, "train_sampler": {"steps": 0}}},
    ),
    AblationRow("lr 3e-3", "Adam learning rate 0.003 (decay as shared)", train={"optim": {"lr": 3e-3}}),
    AblationRow(
        "inference 50 steps",
        "inference chains of 50 Langevin steps (same fit as the shared settings)",
        sampler={"steps": 50},
    ),
    AblationRow("256x2 net", "a 256-wide energy net (costlier steps)", train={"network": {"width": 256}}),
    AblationRow(
        "cumulative return",
        "G = the return-to-go summed, not averaged over the remaining steps",
        train={"data": {"return_definition": "cumulative"}},
    ),
    AblationRow(
        "weight average",
        "the model is the moving average of the weights (decay 0.998, about the last 500 steps), not the last "
        "step's weights",
        train={"optim": {"ema_decay": 0.998}},
    ),
    AblationRow(
        "counter-examples at the positive's G",
        "4 of the 8 counter-examples keep the positive's G and move only the action (the shared settings: all 8 "
        "move a and G from uniform starts)",
        train={"ebm": {"conditional_counter_examples": 4}},
    ),
    AblationRow(
        "inference 128 chains",
        "128 inference chains (same fit as the shared settings)",
        sampler={"num_samples": 128},
    ),
)


# The rows for pointmaze-medium-mixed, where IRvS's test seeds spread (docs/results/pointmaze-medium.md): the
# protocol's IRvS settings on six selection-only seeds, the same fits at less tilt, where the curve flattens on one
# seed, then the candidates, cheapest first, on four of the seeds. Scored at eta_inv 10, the protocol's pick there
# (selection seed 100 in the committed run).
MEDIUM_SEEDS = (100, 101, 102, 103, 104, 105)
MEDIUM_CANDIDATE_SEEDS = MEDIUM_SEEDS[:4]
MEDIUM_ETAS = (10.0,)
MEDIUM_ROWS: tuple[AblationRow, ...] = (
    AblationRow("protocol", "the protocol's IRvS settings", etas=MEDIUM_ETAS),
    AblationRow(
        "protocol, less tilt",
        "the protocol row's fits scored at eta_inv 1 and 3",
        etas=(1.0, 3.0),
        seeds=MEDIUM_SEEDS[:2],
    ),
    AblationRow(
        "4x budget",
        "the protocol's settings for 4x the CPU seconds, scored at 1x, 2x and 4x (the step schedule depends on "
        "the step count alone, so the 1x and 2x models are those of shorter runs)",
        etas=MEDIUM_ETAS,
        budget=4.0,
        fractions=(0.25, 0.5),
        seeds=MEDIUM_SEEDS[:1],
    ),
    AblationRow(
        "3-step counter-example chains",
        "counter-examples from 3-step Langevin chains (the protocol's: 10): cheaper steps, about twice as many",
        train={"ebm": {"train_sampler": {"steps": 3}}},
        etas=MEDIUM_ETAS,
        seeds=MEDIUM_CANDIDATE_SEEDS,
    ),
    AblationRow(
        "cosine schedule",
        "the learning rate falls as half a cosine over the CPU-second budget, to 0 at its end (the protocol's "
        "since the settings measurement; these fits had x0.99 every 100 steps, 0.8x by the end of a run)",
        train={"optim": {"lr_schedule": "cosine"}},
        etas=MEDIUM_ETAS,
        seeds=MEDIUM_CANDIDATE_SEEDS,
    ),
    AblationRow(
        "inference 50 steps",
        "inference chains of 50 Langevin steps (the protocol's: 20); the protocol row's fits",
        sampler={"steps": 50},
        etas=MEDIUM_ETAS,
        seeds=MEDIUM_CANDIDATE_SEEDS,
    ),
)


# ReLU (the paper's) against SiLU in IRvS's energy net, on every dataset at the protocol's settings: on the
# kitchen's learnability check a 128x2 SiLU net cloned the controller at 3.10 tasks per episode after 40k steps,
# the ReLU one at 1.38 after 120k (docs/results/kitchen-data.md). Scored at each tilt the protocol picks from.
ACTIVATION_ETAS = (0.0, 1.0, 3.0, 10.0)
ACTIVATION_ROWS: tuple[AblationRow, ...] = (
    AblationRow(
        "protocol", "the protocol's IRvS settings (a ReLU energy net, the paper's)", etas=ACTIVATION_ETAS
    ),
    AblationRow(
        "SiLU energy net",
        "the protocol's settings with SiLU x * sigmoid(x) in the energy net (E smooth in (a, G), its minima curved)",
        train={"network": {"activation": "silu"}},
        etas=ACTIVATION_ETAS,
    ),
    # IBC's energy net is the same module: the choice is measured for it alike (one rule for every method). It
    # has no return to tilt toward, so one eta_inv.
    AblationRow("IBC", "IBC at the protocol's settings (a ReLU energy net)", etas=(0.0,), algo="ibc"),
    AblationRow(
        "IBC, SiLU energy net",
        "IBC at the protocol's settings with SiLU in its energy net",
        train={"network": {"activation": "silu"}},
        etas=(0.0,),
        algo="ibc",
    ),
)

ABLATION_SETS: dict[str, AblationSet] = {
    "shared": AblationSet(
        "one change per row to the settings every project method shares, on the protocol's selection seed",
        ABLATION_ROWS,
        ABLATION_DATASETS,
    ),
    "pointmaze-medium": AblationSet(
        "why IRvS's seeds spread on pointmaze-medium-mixed: the protocol's IRvS settings with one change per row, "
        "on selection-only training seeds",
        MEDIUM_ROWS,
        ("pointmaze-medium-mixed",),
        seeds=MEDIUM_SEEDS,
        base="protocol",
        file="ablation-pointmaze-medium.json",
        paths=True,
        plots=("protocol",),
    ),
    "activation": AblationSet(
        "the energy net's nonlinearity: IRvS's and IBC's protocol settings with ReLU and with SiLU, on every "
        "dataset, on the selection seed",
        ACTIVATION_ROWS,
        ("pointmaze-umaze-mixed", "pointmaze-medium-mixed", "kitchen-partial", "kitchen-mixed"),
        base="protocol",
        file="ablation-activation.json",
    ),
}
