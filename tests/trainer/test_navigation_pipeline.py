"""The navigation reproduction end to end on a tiny budget: evaluations spread over worker processes give the
same results as in one process, and the command records its own time."""

from __future__ import annotations

import json

from trainer.experiments.navigation.configuration import NavigationConfig
from trainer.experiments.navigation.pipeline import run_navigation


def _tiny(jobs: int) -> NavigationConfig:
    return NavigationConfig(
        size=300,
        seeds=(0,),
        # Another seed chooses eta_inv, so the IRvS test roll-outs wait for the selection (the second wave).
        selection_seed=5,
        test_episodes=6,
        selection_episodes=6,
        eta_grid=(0.0, 3.0),
        experiments=("delta", "radius"),
        deltas=(0.1,),
        radii=(0.1, 0.2),
        steps=20,
        jobs=jobs,
        trajectory_delta=0.1,
        trajectory_starts=2,
        algos=("irvs", "bc"),
    )


def test_parallel_evaluation_equals_serial_and_the_command_is_timed(tmp_path):
    rows = {}
    for jobs in (1, 2):
        docs = tmp_path / f"docs{jobs}"
        run_navigation(tmp_path / f"work{jobs}", docs, _tiny(jobs), command="test")
        rows[jobs] = {e: json.loads((docs / f"{e}.json").read_text()) for e in ("delta", "radius")}
    for exp in ("delta", "radius"):
        assert rows[1][exp]["rows"] == rows[2][exp]["rows"]
        timed = rows[2][exp]["command_timings"]
        assert set(timed["wall"]) == set(timed["cpu"]) == {"train", "evaluate", "experiments", "total"}
        # The workers' CPU seconds are counted: training alone ran in other processes.
        assert timed["cpu"]["train"] > 0 and timed["cpu"]["evaluate"] > 0
    # Every roll-out was done before the experiments' own pass read it: each run's cache holds its episodes.
    radius_rows = rows[2]["radius"]["rows"]
    assert [r["radius"] for r in radius_rows] == [0.1, 0.2]
    assert all(len(r["algos"]["irvs"]["per_seed"]) == 1 for r in radius_rows)
