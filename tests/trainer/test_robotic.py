"""The robotic protocol on tiny data: equal CPU budget, selection on its own seed and episodes, one results row
per (dataset, method, seed), curves, cached fits and evaluations, and a page rewritten from the JSON alone."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from service.protocol.sampler import SamplerSpec

pytest.importorskip("d3rlpy")

from trainer.experiments.robotic.configuration import (  # noqa: E402
    SELECTION_SEED_BASE,
    TEST_SEED_BASE,
    DatasetSpec,
    RoboticConfig,
)
from trainer.experiments.robotic.graph import Timing, estimated_seconds, run_robotic  # noqa: E402
from trainer.experiments.robotic.protocol import best_kitchen_irvs, export_kitchen, pick_eta  # noqa: E402
from trainer.experiments.robotic.report import (  # noqa: E402
    claims,
    from_nothing_hours,
    write_doc,
    write_results_json,
)

# The protocol's shared settings with short inference chains: what the rollouts find is not under test here.
SMALL_TRAIN = dataclasses.replace(RoboticConfig().train, inference=SamplerSpec(steps=5, num_samples=8))


def test_protocol_rows_selection_cache_and_page(tmp_path) -> None:
    config = RoboticConfig(
        train=SMALL_TRAIN,
        datasets=[DatasetSpec("pm-tiny", "pointmaze", "mixed", 4)],
        algos=("irvs", "bc", "iql"),
        seeds=(0, 1),
        cpu_seconds=0.4,
        curve_fractions=(0.5,),
        test_episodes=2,
        curve_episodes=1,
        selection_episodes=1,
        eta_grid={"irvs": (0.0, 1.0)},
        jobs=2,
    )
    work = tmp_path / "work"
    seen: list[dict] = []
    results = run_robotic(
        work,
        config,
        progress=False,
        skip_controller=True,
        command="trainer reproduce robotic --x",
        on_dataset=seen.append,
    )
    rows = results["rows"]
    # The dataset is reported once, when all of it is in.
    assert [s["rows"] for s in seen] == [rows] and list(seen[0]["datasets"]) == ["pm-tiny"]
    assert sorted((r["algo"], r["seed"]) for r in rows) == [
        ("bc", 0), ("bc", 1), ("iql", 0), ("iql", 1), ("irvs", 0), ("irvs", 1)
    ]  # fmt: skip
    for row in rows:
        assert row["budget_cpu_seconds"] == 0.4 and row["steps"] > 0
        assert row["samples"] == row["steps"] * row["batch_size"]
        assert row["test_env_seeds"] == [
            TEST_SEED_BASE + 1000 * row["seed"],
            TEST_SEED_BASE + 1000 * row["seed"] + 1,
        ]
        assert len(row["returns"]) == 2
        assert [p["fraction"] for p in row["curve"]] == [0.5, 1.0]
        assert row["curve"][0]["cpu_seconds"] <= row["curve"][1]["cpu_seconds"]
    # eta_inv comes from the selection seed's model on the selection episodes, and only IRvS has a grid here.
    selection = results["selection"]["pm-tiny"]
    assert list(selection) == ["irvs"] and selection["irvs"]["eta_inv"] in (0.0, 1.0)
    assert list(selection["irvs"]["selection_se"]) == list(selection["irvs"]["selection_returns"])
    assert {r["eta_inv"] for r in rows if r["algo"] == "irvs"} == {selection["irvs"]["eta_inv"]}
    assert TEST_SEED_BASE + 1000 * max(config.seeds) + config.test_episodes < SELECTION_SEED_BASE
    assert any(
        f"seed{config.selection_seed}-" in p.name for p in (work / "runs" / "pm-tiny" / "irvs").iterdir()
    )
    # Everything is cached: a second run (in this process) trains and rolls out nothing and gives the same rows.
    config.jobs = 1
    fits = sorted(work.glob("runs/**/fit.json"))
    evals = sorted((work / "evals").iterdir())
    stamps = [f.stat().st_mtime_ns for f in fits + evals]
    again = run_robotic(
        work, config, progress=False, skip_controller=True, command="trainer reproduce robotic --x"
    )
    assert again["rows"] == rows
    assert [f.stat().st_mtime_ns for f in fits + evals] == stamps
    assert sorted((work / "evals").iterdir()) == evals
    # Each invocation's wall and CPU seconds: the first from an empty work folder, the cached rerun not.
    timings = again["timings"]
    assert [t["from_empty_work"] for t in timings] == [True, False]
    assert [t["complete"] for t in timings] == [True, True]
    assert timings[0]["tasks_done"] == 1 + 1 + 3 * 2  # data, the IRvS selection, 3 methods x 2 seeds
    assert [t["jobs"] for t in timings] == [2, 1]
    # The first trained and rolled out (its workers' CPU counted once they ended); the cached rerun only read.
    assert timings[0]["wall_seconds"] > 0 and timings[0]["cpu_seconds"] > 0
    assert all(t["wall_seconds"] >= 0 and t["cpu_seconds"] >= 0 for t in timings)
    # The page and the JSON: the page comes back from the JSON alone.
    docs = tmp_path / "docs"
    write_results_json(again, docs / "robotic")
    page = write_doc(
        json.loads((docs / "robotic" / "results.json").read_text()), docs / "robotic.md", command="c"
    )
    text = page.read_text()
    assert "**0 CPU seconds**" in text  # the budget as the page rounds it
    assert "## Which claims hold" in text and "pm-tiny: IRvS" in text
    assert "## How long it takes" in text
    assert (docs / "robotic" / "pm-tiny-curve.png").stat().st_size > 0
    assert len(claims(results)) == 1
    # A cached-only run with a third seed reports the cached cells and names the missing ones, training nothing.
    config.seeds, config.cached_only = (0, 1, 2), True
    partial = run_robotic(work, config, progress=False, skip_controller=True, command="c")
    assert partial["rows"] == rows
    assert partial["missing"] == ["pm-tiny irvs seed 2", "pm-tiny bc seed 2", "pm-tiny iql seed 2"]
    assert not any("seed2-" in p.name for p in (work / "runs" / "pm-tiny" / "bc").iterdir())
    assert "**Not run yet**" in write_doc(partial, docs / "partial.md", command="c").read_text()


def test_kitchen_model_is_the_irvs_run_chosen_on_selection_episodes(tmp_path) -> None:
    from service.model import load_model

    config = RoboticConfig(
        train=SMALL_TRAIN,
        datasets=[DatasetSpec("kitchen-tiny", "kitchen", "mixed", 2)],
        algos=("irvs",),
        seeds=(0, 1),
        cpu_seconds=0.3,
        curve_fractions=(),
        test_episodes=1,
        selection_episodes=1,
        eta_grid={"irvs": (2.0,)},
        method_inference={"irvs": {"num_samples": 12}},
    )
    results = run_robotic(tmp_path / "work", config, progress=False, skip_controller=True, command="c")
    # Every evaluation (selection and test) used the method's inference settings over the run's own.
    evals = [json.loads(f.read_text()) for f in (tmp_path / "work" / "evals").iterdir()]
    assert evals and all(e["sampler"] == {"num_samples": 12} for e in evals)
    rows = results["rows"]
    assert all("selection_return" in r for r in rows)
    best = best_kitchen_irvs(results)
    assert best["selection_return"] == max(r["selection_return"] for r in rows)
    card = load_model(export_kitchen(results, tmp_path / "kitchen.onnx", tmp_path / "work")).card
    assert not Path(best["run_dir"]).is_absolute()
    assert card.algorithm == "irvs" and card.env_id == "irvs/FrankaKitchen-v1"
    assert card.sampler.eta_inv == 2.0 == card.evaluation["eta_inv"]
    # The card serves what was scored: the method's chains, the run's own steps.
    assert card.sampler.num_samples == 12 and card.sampler.steps == SMALL_TRAIN.inference.steps
    assert card.evaluation["dataset"] == "kitchen-tiny" and card.evaluation["budget_cpu_seconds"] == 0.3
    assert card.evaluation["test_normalized_score"] == best["normalized_score"]
    assert card.training.seed == best["seed"]


def test_eta_is_the_least_tilt_within_one_standard_error_of_the_best() -> None:
    grid = (0.0, 1.0, 3.0, 10.0)
    means = {"0.0": 0.45, "1.0": 0.35, "3.0": 0.20, "10.0": 0.55}
    errors = {"0.0": 0.11, "1.0": 0.11, "3.0": 0.09, "10.0": 0.11}
    assert pick_eta(grid, means, errors, "best") == 10.0
    assert pick_eta(grid, means, errors, "one_se") == 0.0  # 0.45 >= 0.55 - 0.11
    # A best that stands out by more than its SE is kept; ties go to the first listed under both rules.
    assert pick_eta(grid, {**means, "10.0": 0.70}, errors, "one_se") == 10.0
    tied = dict.fromkeys(means, 0.3)
    assert pick_eta(grid, tied, dict.fromkeys(means, 0.0), "best") == 0.0
    assert pick_eta(grid, tied, dict.fromkeys(means, 0.0), "one_se") == 0.0
    with pytest.raises(ValueError, match="selection_rule must be one of best, one_se"):
        pick_eta(grid, means, errors, "median")
    with pytest.raises(ValueError, match="selection_rule must be one of"):
        RoboticConfig(selection_rule="top")


def test_task_estimates_put_the_long_tasks_first() -> None:
    cfg = RoboticConfig()
    specs = {spec.name: spec for spec in cfg.datasets}
    kitchen, umaze = specs["kitchen-mixed"], specs["pointmaze-umaze-mixed"]
    # A selection releases a test row, so it counts one; kitchen episodes and energy models cost the most.
    assert estimated_seconds(cfg, kitchen, "irvs", "selection") > estimated_seconds(
        cfg, kitchen, "irvs", "test"
    )
    assert estimated_seconds(cfg, kitchen, "irvs", "test") > estimated_seconds(cfg, kitchen, "bc", "test")
    assert estimated_seconds(cfg, kitchen, "bc", "test") > estimated_seconds(cfg, umaze, "bc", "test")
    assert estimated_seconds(cfg, kitchen, None, "data") > estimated_seconds(cfg, umaze, None, "data")
    # Every test row costs at least its training budget.
    assert all(
        estimated_seconds(cfg, spec, algo, "test") >= cfg.cpu_seconds
        for spec in cfg.datasets
        for algo in cfg.algos
    )


def test_the_time_from_nothing_sums_the_lines_up_to_the_first_complete_run() -> None:
    def line(wall: float, empty: bool, complete: bool, cached: bool = False) -> dict:
        return {"wall_seconds": wall, "from_empty_work": empty, "complete": complete, "cached_only": cached}

    stopped, resumed, page = line(7200, True, False), line(1800, False, True), line(10, False, True, True)
    assert from_nothing_hours([stopped, resumed, page]) == (2.5, 2)
    assert from_nothing_hours([line(3600, True, True), page]) == (1.0, 1)
    # A cached-only line does not finish a run; a folder that was not empty at first gives no figure.
    assert from_nothing_hours([stopped, page]) is None
    assert from_nothing_hours([resumed, page]) is None
    assert from_nothing_hours([]) is None


def test_a_stopped_run_keeps_its_timing_line(tmp_path) -> None:
    config = RoboticConfig(datasets=[DatasetSpec("pm-tiny", "pointmaze", "mixed", 4)])
    first = Timing(tmp_path, config)
    first.tasks = 3
    first.record(complete=False)  # the last rewrite of a run killed after its third task
    resumed = Timing(tmp_path, config)
    beside = Timing(tmp_path, config)  # another invocation on the same folder at the same time
    resumed.record(complete=False)
    beside.record(complete=True)
    resumed.tasks = 2
    resumed.record(complete=True)
    lines = resumed.history()
    assert [(t["from_empty_work"], t["complete"], t["tasks_done"]) for t in lines] == [
        (True, False, 3),
        (False, True, 0),
        (False, True, 2),
    ]
