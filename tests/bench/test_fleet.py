"""`python -m bench.fleet`: the N search, the miss rule, the success comparison and the report, and one short run
end to end on the tiny model (a real service, real robot processes, live episodes). No speed is asserted: the
figures come from full runs (docs/benchmarks.md)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bench import fleet
from bench.fleet_report import search_n_max, success_comparison, trial_row
from bench.fleet_robots import MeteredPolicy, TooFewSteps
from clients.controller import ControllerConfig, FixedRateController


def _threshold(limit: int, calls: list[int]):
    def passes(n: int) -> bool:
        calls.append(n)
        return n <= limit

    return passes


@pytest.mark.parametrize("threshold", [1, 5, 8, 37, 64, 100, 255])
def test_search_finds_the_largest_passing_n_trying_each_once(threshold: int) -> None:
    calls: list[int] = []
    low, high = search_n_max(_threshold(threshold, calls), start=8, limit=256)
    assert (low, high) == (threshold, threshold + 1)
    assert len(calls) == len(set(calls))


def test_search_edges_and_resolution() -> None:
    assert search_n_max(lambda n: False, start=8, limit=64) == (0, 1)
    assert search_n_max(lambda n: True, start=8, limit=64) == (64, None)
    assert search_n_max(lambda n: n <= 3, start=1, limit=3) == (3, None)
    # Within an eighth: 100 passes, the gap to the first failure is at most 12.
    low, high = search_n_max(lambda n: n <= 100, start=8, limit=256, resolution=0.125)
    assert low <= 100 < high and high - low <= 12
    with pytest.raises(ValueError):
        search_n_max(lambda n: True, limit=0)


def _robot(
    ticks: int, misses: int, latencies: list[float], steps: list[int | None], too_few: int = 0
) -> dict:
    stats = {"ticks": ticks, "misses": misses, "late_dropped": 0, "errors": too_few, "overruns": 0}
    return {"stats": stats, "latencies_ms": latencies, "steps": steps, "too_few_steps": too_few}


def test_trial_row_counts_misses_and_cpu_per_action() -> None:
    clean = {"robots": [_robot(10, 0, [10.0] * 10, [20] * 10)] * 2, "own_cpu_s": 0.5, "service_cpu_s": 1.0,
             "window_s": 1.0}  # fmt: skip
    row = trial_row([clean], 0.08)
    assert row["passed"] and row["robots"] == 2 and row["ticks"] == 20 and row["misses"] == 0
    assert row["answers"] == 20 and row["service_cpu_ms_per_action"] == pytest.approx(50.0)
    assert row["robot_cpu_ms_per_action"] == pytest.approx(25.0)
    assert row["steps_mean"] == 20 and row["p50_ms"] == 10.0
    # One answer that ran no step is a miss, and the trial fails.
    short = {**clean, "robots": [_robot(10, 1, [10.0] * 10, [20] * 9 + [0], too_few=1)]}
    row = trial_row([clean, short], 0.08)
    assert not row["passed"] and row["misses"] == 1 and row["too_few_steps"] == 1 and row["steps_min"] == 0
    # Refused requests are misses, counted by status.
    refused = {**clean, "robots": [{**_robot(10, 2, [10.0] * 8, [20] * 8), "errors": {"429": 2}}] * 2}
    row = trial_row([refused], 0.08)
    assert row["misses"] == 4 and row["errors_by_kind"] == {"429": 4} and not row["passed"]
    # A robot whose thread died fails the trial with its error, though every row that came back is clean.
    died = {**clean, "crashed": [{"robot": 1, "error": "RuntimeError: gone"}]}
    row = trial_row([died], 0.08)
    assert row["misses"] == 0 and row["crashed"] == 1 and not row["passed"]
    assert row["crash_errors"] == ["RuntimeError: gone"]
    assert trial_row([clean], 0.08)["crashed"] == 0


def test_success_comparison_pairs_seeds() -> None:
    reference = [
        {"seed": s, "tasks": t, "success": False} for s, t in zip(range(4), [1, 0, 2, 1], strict=True)
    ]
    same = success_comparison(reference, reference)
    assert same["within_one_se"] and same["difference_mean"] == 0 and same["paired_episodes"] == 4
    worse = [{**e, "tasks": 0} for e in reference]
    assert not success_comparison(worse, reference)["within_one_se"]


def test_an_answer_with_too_few_steps_is_a_miss(tiny_models: dict[str, Path]) -> None:
    from clients.local import LocalPolicy

    class Robot:
        def request_settings(self) -> dict:
            return {"session": "r0"}

    policy = MeteredPolicy(
        LocalPolicy(tiny_models["irvs"], threads=1), Robot(), min_steps=3, default_steps=None
    )
    obs = np.zeros(2, dtype=np.float32)
    policy.infer(obs[None], steps=3)
    with pytest.raises(TooFewSteps):
        policy.infer(obs[None], steps=2)
    applied: list[np.ndarray] = []
    config = ControllerConfig(rate_hz=50, act_dim=2, deadline_s=0.02)
    with FixedRateController(policy, lambda: obs, applied.append, config, steps=0) as controller:
        stats = controller.run(ticks=3)
    assert stats.misses == 3 and stats.errors == 3 and policy.meter.too_few_steps == 4
    assert policy.meter.steps == [3, 2, 0, 0, 0]


def test_fleet_runs_end_to_end(
    tiny_models: dict[str, Path], tiny_dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "fleet.json"
    argv = ["--models", "kitchen", "--kitchen-model", str(tiny_models["irvs"]), "--dataset", str(tiny_dataset),
            "--contenders", "http,zenoh,ort-cold,torch-warm", "--n", "2", "--rate-hz", "20", "--duration-s", "1",
            "--warmup-s", "0.5", "--threads", "1", "--live-episodes", "2", "--live-robots", "1", "--op-n", "2",
            "--work", str(tmp_path / "work"), "--json", str(out)]  # fmt: skip
    assert fleet.main(argv) == 0
    report = json.loads(out.read_text())
    (model,) = report["models"]
    trials = {t["contender"]: t for t in model["trials"]}
    assert set(trials) == {"http", "zenoh", "ort-cold", "torch-warm"}
    for row in trials.values():
        assert row["robots"] == 2 and row["ticks"] > 0 and row["robot_cpu_ms_per_action"] > 0
    # In-process samplers run the card's steps, every one of them.
    assert trials["ort-cold"]["steps_mean"] == trials["ort-cold"]["steps_min"] == 5
    assert trials["http"]["service_cpu_ms_per_action"] > 0
    live = model["live"]
    assert len(live["episodes"]) == 2 and len(live["reference"]) == 2
    assert {e["seed"] for e in live["episodes"]} == {e["seed"] for e in live["reference"]}
    assert live["comparison"]["paired_episodes"] == 2
    assert report["machine"]["load_start"] and report["command"].startswith("python -m bench.fleet")
    assert trials["http"]["service_switches_per_action"] > 0
    # The docs' tables come from the JSON.
    assert fleet.main(["--render", str(out)]) == 0
    assert "Live episodes at N = 2" in capsys.readouterr().out
