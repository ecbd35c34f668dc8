"""Shared fixtures: a tiny generated dataset, tiny trained runs of every algorithm and their ONNX exports.

Everything is session-scoped and built once per test session (a few seconds in all): tiny nets, ~20 steps.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

ALGOS = ("irvs", "ibc", "bc", "rvs", "rvs-target")
TINY_STEPS = 20

# Overrides of the cpu preset that make a run take well under a second; the model is untrained but real.
TINY_OVERRIDES: dict = {
    "threads": 1,
    "log_every": 10,
    "network": {"width": 16, "depth": 2},
    "rvs": {"width": 16, "depth": 1, "num_atoms": 11},
    "optim": {"batch_size": 32, "steps": TINY_STEPS},
    "ebm": {"num_counter_examples": 4, "train_sampler": {"steps": 3}},
    "inference": {"steps": 5, "num_samples": 4},
}


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small didactic four-goal-room Minari dataset folder (20 episodes)."""
    from trainer.datagen.didactic import generate_didactic

    root = tmp_path_factory.mktemp("tiny_dataset")
    return Path(generate_didactic(str(root / "didactic"), episodes=20, seed=0, progress=False))


@pytest.fixture(scope="session")
def tiny_runs(tiny_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """algo -> run folder trained for TINY_STEPS steps on `tiny_dataset` with a tiny net."""
    from trainer.config import merge, preset
    from trainer.fit import fit

    root = tmp_path_factory.mktemp("tiny_runs")
    runs: dict[str, Path] = {}
    for algo in ALGOS:
        overrides = json.loads(json.dumps(TINY_OVERRIDES))
        overrides.update(algo=algo, dataset=str(tiny_dataset))
        if algo == "rvs":
            overrides["inference"]["eta_inv"] = 10.0
        config = merge(preset("cpu"), overrides)
        fit(config, root / algo, progress=False)
        runs[algo] = root / algo
    return runs


@pytest.fixture(scope="session")
def tiny_models(tiny_runs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """algo -> exported .onnx file of the matching tiny run."""
    from trainer.export import export_run

    root = tmp_path_factory.mktemp("tiny_models")
    return {algo: export_run(run, root / f"{algo}.onnx") for algo, run in tiny_runs.items()}
