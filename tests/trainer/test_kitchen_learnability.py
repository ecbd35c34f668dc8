"""The kitchen checks: the noisy scripted controller does all four tasks on seeded evaluation starts, and the
learnability check runs end to end (data, BC fit, roll-outs, per-phase errors), cached, on a tiny budget."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from trainer.datagen.kitchen import COMPLETE_ORDER
from trainer.experiments.kitchen_learnability import (
    LearnabilityConfig,
    controller_check,
    main,
    run,
    table,
)
from trainer.experiments.kitchen_learnability_report import (
    best,
    data_id,
    learnability_line,
    passes,
    result_name,
    rows_of,
    write_page,
)


def test_noisy_controller_does_all_four_tasks() -> None:
    report = controller_check(2, seed=50_000, noise=0.05)
    assert report["episodes"] == 2 and report["noise"] == 0.05
    assert report["all_four_rate"] == 1.0 and report["mean_tasks"] == 4.0
    assert set(report["per_task_rate"]) == set(COMPLETE_ORDER)
    # The env ends an episode once all four are done, inside its 280-step limit.
    assert report["max_steps"] < 280
    # The same seeds give the same episodes (each episode's noise has its own generator).
    assert controller_check(1, seed=50_001, noise=0.05)["tasks"] == report["tasks"][1:]


def test_learnability_check_runs_end_to_end_and_caches(tmp_path) -> None:
    cfg = LearnabilityConfig(
        data_episodes=2, eval_episodes=2, heldout_episodes=1, steps=40, width=32, depth=2, batch_size=64
    )
    result = run(cfg, tmp_path).to_dict()
    assert result["controller"]["episodes"] == result["policy"]["episodes"] == 2
    assert result["fit"]["steps"] == 40 and result["data"]["episodes"] == 2
    assert result["ratio"] == result["policy"]["mean_tasks"] / result["controller"]["mean_tasks"]
    assert result["passes"] == (result["ratio"] >= 0.9)
    # Every held-out step falls in some controller phase; the phases of the first task are among them.
    phases = result["phases"]
    assert phases["all"]["steps"] == sum(row["steps"] for name, row in phases.items() if name != "all")
    assert any(name.startswith("microwave:") for name in phases)
    assert "| BC 32x2, 40 steps |" in table(result)
    # The clone check: BC's action error at its data's states; no energy, so no minimum check.
    assert result["clone"]["action_mse"] > 0 and result["clone"]["pick_below_data"] is None
    # Every episode short of four tasks is rolled out again with the controller's phase where it ends.
    short = [t for t in result["policy"]["tasks"] if t < 4]
    assert len(result["failures"].get("episodes", [])) == len(short)
    for row in result["failures"].get("episodes", []):
        assert row["phase"].split(":")[0] in COMPLETE_ORDER and row["tail_error"] >= 0
    # A second run finds the controller check, the data and the fit in the work folder.
    fit_file = next((tmp_path / "runs").glob("bc-*/fit.json"))
    checks_file = next((tmp_path / "runs").glob("bc-*/checks-*.json"))
    check_file = next((tmp_path / "controller").glob("check-*.json"))
    stamp, check_stamp = fit_file.stat().st_mtime_ns, check_file.stat().st_mtime_ns
    out = tmp_path / "result.json"
    docs = tmp_path / "docs"
    args = ["--work", str(tmp_path), "--out", str(out), "--docs", str(docs)]
    args += ["--data-episodes", "2", "--eval-episodes", "2"]
    args += [
        "--heldout-episodes",
        "0",
        "--steps",
        "40",
        "--width",
        "32",
        "--depth",
        "2",
        "--batch-size",
        "64",
    ]
    assert main(args) == 0
    assert fit_file.stat().st_mtime_ns == stamp and check_file.stat().st_mtime_ns == check_stamp
    again = json.loads(out.read_text())
    assert again["policy"]["tasks"] == result["policy"]["tasks"] and again["phases"] == {}
    # Other held-out settings are other checks; the first run's are still there to be found again.
    assert checks_file.is_file() and len(list(checks_file.parent.glob("checks-*.json"))) == 2
    stamp = checks_file.stat().st_mtime_ns
    assert run(cfg, tmp_path).to_dict()["policy"] == result["policy"]
    assert checks_file.stat().st_mtime_ns == stamp
    # The page: the saved result, its row and the verdict; the robotic page's sentence reads the same result.
    saved = docs / "kitchen-data" / result_name(again)
    assert json.loads(saved.read_text())["policy"]["tasks"] == again["policy"]["tasks"]
    page = (docs / "kitchen-data.md").read_text()
    assert f"| BC 32x2 on 2 `complete` episodes | {data_id(again)} | 40 steps × 64" in page
    # One training seed: the verdict waits for three.
    assert "**Bar not met**" in page and "--docs" in page
    assert f"{again['policy']['mean_tasks']:.2f} tasks per episode" in learnability_line(docs)


def _fake(seed: int, tasks: float, floor: float = 0.0, algo: str = "bc") -> dict:
    config = {**LearnabilityConfig(algo=algo, train_seed=seed, obs_std_floor=floor).__dict__}
    return {
        "config": config,
        "controller": {
            "mean_tasks": 4.0,
            "noise": 0.05,
            "episodes": 50,
            "all_four_rate": 1.0,
            "mean_steps": 240,
        },
        "policy": {"mean_tasks": tasks, "episodes": 50, "all_four_rate": tasks / 4, "mean_steps": 240},
        "fit": {"steps": config["steps"], "cpu_seconds": 200.0},
        "data": {"path": "/x/irvs/kitchen/complete-v9", "episodes": config["data_episodes"]},
        "ratio": tasks / 4.0,
    }


def test_page_rows_are_recipes_and_the_verdict_needs_three_seeds() -> None:
    results = [_fake(0, 3.2), _fake(1, 3.8), _fake(0, 4.0, floor=0.01)]
    rows = rows_of(results)
    assert [len(row["runs"]) for row in rows] == [2, 1]
    assert abs(rows[0]["mean_tasks"] - 3.5) < 1e-9 and rows[0]["se"] > 0
    # The single 4.0 run is the best ratio, but no row has three seeds yet: nothing passes.
    assert not any(passes(row) for row in rows)
    assert best(results)["mean_tasks"] == 4.0
    results += [_fake(2, 3.9)]
    top = best(results)
    assert len(top["runs"]) == 3 and abs(top["mean_tasks"] - 3.6333333) < 1e-6 and passes(top)
    # A different floor or seed is a different saved file.
    assert len({result_name(r) for r in results}) == 4
    # Energy-model rows stand beside BC's but never carry the bar, however well they score.
    energy = [_fake(seed, 4.0, algo="irvs") for seed in range(3)]
    assert best(results + energy)["mean_tasks"] == top["mean_tasks"]
    assert best(results + energy, "irvs")["mean_tasks"] == 4.0
    assert len({result_name(r) for r in results + energy}) == 7
    assert all(result_name(r).startswith("irvs-") and "-c10" in result_name(r) for r in energy)


def test_energy_model_learnability_check_runs_and_stands_beside_bc(tmp_path) -> None:
    cfg = LearnabilityConfig(
        algo="irvs",
        data_episodes=2,
        eval_episodes=2,
        heldout_episodes=1,
        steps=20,
        width=32,
        depth=2,
        batch_size=32,
        chain_steps=2,
        counter_examples=4,
        proposal_scale=0.1,
        proposal_samples=6,
    )
    result = run(cfg, tmp_path).to_dict()
    saved = json.loads(next((tmp_path / "runs").glob("irvs-*/fit.json")).read_text())["config"]
    assert saved["algo"] == "irvs" and saved["ebm"]["train_sampler"]["steps"] == 2
    assert saved["ebm"]["num_counter_examples"] == 4 and saved["inference"]["eta_inv"] == 0.0
    assert saved["ebm"]["proposal_scale"] == 0.1 and saved["ebm"]["proposal_samples"] == 6
    assert result["policy"]["episodes"] == 2 and result["phases"]["all"]["steps"] > 0
    name = "IRvS 32x2, 2-step chains x 4, ranking NCE over 6 draws at std 0.1"
    assert f"| {name}, 20 steps |" in table(result)
    assert 0.0 <= result["clone"]["pick_below_data"] <= 1.0 and 0 < result["clone"]["states"] <= 500
    assert "-q0.1x6" in result_name(result)
    # Its page before any BC row says the bar waits for BC; the robotic page's sentence has nothing to say.
    docs = tmp_path / "docs"
    result["command"] = "python -m trainer.experiments.kitchen_learnability --algo irvs"
    page = write_page(result, docs).read_text()
    assert f"{name} on 2 `complete` episodes" in page
    assert "## The actions at the data's states" in page and "pick below the data's action" in page
    assert "**Bar not measured**" in page and learnability_line(docs) is None


def test_unknown_algo_is_refused() -> None:
    with pytest.raises(ValueError, match="bc, irvs, ibc"):
        LearnabilityConfig(algo="cql")


def test_a_stopped_fit_resumes_from_its_last_checkpoint(tmp_path) -> None:
    args = [
        "--work",
        str(tmp_path),
        "--data-episodes",
        "2",
        "--eval-episodes",
        "1",
        "--heldout-episodes",
        "0",
    ]
    args += ["--steps", "6000", "--width", "32", "--depth", "2", "--batch-size", "32"]
    command = [sys.executable, "-m", "trainer.experiments.kitchen_learnability", *args]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    child = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 600
        while not list(tmp_path.glob("runs/bc-*/checkpoint.pt")):
            assert child.poll() is None and time.monotonic() < end, (
                "the fit ended before its first checkpoint"
            )
            time.sleep(0.05)
    finally:
        child.kill()
        child.wait()
    run_dir = next(tmp_path.glob("runs/bc-*"))
    assert not (run_dir / "fit.json").exists(), "the fit finished before it was stopped"
    assert main(args) == 0
    info = json.loads((run_dir / "fit.json").read_text())
    assert 0 < info["resumed_at_step"] < 6000 and info["steps"] == 6000 and info["cpu_seconds"] > 0
    steps = [json.loads(line)["step"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert steps[-1] == 6000
    # The folder's key is the config without the checkpoints: the saved fit's config has the steps' value.
    assert info["config"]["checkpoint_every"] == 6000
