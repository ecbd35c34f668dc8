"""The robotic ablation on tiny data: rows on the selection seed and episodes at the protocol's budget, the shared
row is the protocol's own selection fit, inference rows reuse their fit, per-method overrides mark which row is
the protocol's IRvS, and the page's section comes from the JSON."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from trainer.experiments.robotic.ablation import ablation_section, episode_maze, plot_set_paths, run_ablation
from trainer.experiments.robotic.ablation_rows import AblationRow, AblationSet
from trainer.experiments.robotic.configuration import SELECTION_SEED_BASE, DatasetSpec, RoboticConfig
from trainer.experiments.robotic.data import generate
from trainer.experiments.robotic.maze_actions import episode_actions, replay
from trainer.experiments.robotic.maze_paths import OUTCOMES, episode_outcomes
from trainer.experiments.robotic.protocol import fit_cached
from trainer.experiments.robotic.report import write_doc

ROWS = (
    AblationRow("shared settings", "the shared settings", etas=(0.0, 3.0)),
    AblationRow("2-step chains", "2-step chains", train={"ebm": {"train_sampler": {"steps": 2}}}),
    AblationRow("inference 3 steps", "3 inference steps", sampler={"steps": 3}),
)


def _config(**changes) -> RoboticConfig:
    spec = DatasetSpec("pm-tiny", "pointmaze", "mixed", 3)
    # No per-method inference settings unless a test gives them: the shared row is then the protocol's.
    changes.setdefault("method_inference", {})
    changes.setdefault("curve_fractions", ())
    return RoboticConfig(datasets=[spec], algos=("irvs",), cpu_seconds=0.3, selection_episodes=2, **changes)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """The tiny dataset, made once for both tests (each has its own work folder for fits and evaluations)."""
    spec = _config().datasets[0]
    return spec, generate(spec, tmp_path_factory.mktemp("data"), progress=False)[0]


def test_rows_selection_episodes_shared_fit_and_section(tmp_path, data) -> None:
    work = tmp_path / "work"
    # No per-method overrides: the shared settings are the protocol's IRvS.
    config = _config(method_train={})
    spec, path = data
    saved = []
    out = run_ablation(
        config, [(spec, path)], work, rows=ROWS, command="c", on_row=lambda r: saved.append(len(r["rows"]))
    )
    assert saved == [1, 2, 3]
    shared, chains, inference = out["rows"]
    # The shared row is the protocol's selection fit itself (same folder), and the protocol's IRvS.
    protocol = fit_cached(config, spec.name, path, "irvs", config.selection_seed, work)
    assert (work / shared["run_dir"]).resolve() == type(work)(protocol["run_dir"]).resolve()
    assert [r["is_protocol"] for r in out["rows"]] == [True, False, False]
    # An inference row scores the same fit with other sampler settings; a training row has a fit of its own.
    assert inference["run_dir"] == shared["run_dir"] and inference["steps"] == shared["steps"]
    assert chains["run_dir"] != shared["run_dir"]
    assert list(shared["selection_returns"]) == ["0", "3"] and list(chains["selection_returns"]) == ["3"]
    for row in out["rows"]:
        assert row["budget_cpu_seconds"] == 0.3 and row["steps"] > 0
        assert row["best_return"] == max(row["selection_returns"].values())
        assert "infonce" in row["final_metrics"]
    assert out["selection_env_seeds"] == [SELECTION_SEED_BASE, SELECTION_SEED_BASE + 1]
    evals = sorted((work / "evals").iterdir())
    # Cached: again, nothing is trained or rolled out and the rows are the same.
    again = run_ablation(config, [(spec, path)], work, rows=ROWS, command="c")
    assert again["rows"] == out["rows"] and sorted((work / "evals").iterdir()) == evals
    text = "\n".join(ablation_section(json.loads(json.dumps(out))))
    assert (
        "**shared settings** (the protocol's IRvS settings)" in text and "| - |" in text
    )  # eta_inv 0 only on the shared row
    assert "Not run yet" in "\n".join(ablation_section(None))
    # A stopped run: the rows it did not reach are named; a smaller budget than the comparison's is said.
    stopped = "\n".join(ablation_section({**out, "rows": out["rows"][:1]}, protocol_cpu_seconds=1.2))
    assert (
        "Rows not run yet (the same command runs them, reusing the rows above): 2-step chains, inference"
        in stopped
    )
    assert "0.25x the budget of this page's comparison, 1.2 CPU seconds" in stopped


def test_method_overrides_move_the_protocol_row_and_leave_other_methods(tmp_path, data) -> None:
    work = tmp_path / "work"
    config = _config(method_train={"irvs": ROWS[1].train})
    spec, path = data
    assert config.train_config("irvs", path, 0).ebm.train_sampler.steps == 2
    assert config.train_config("ibc", path, 0).ebm.train_sampler.steps == 10
    out = run_ablation(config, [(spec, path)], work, rows=ROWS[:2], command="c")
    assert [r["is_protocol"] for r in out["rows"]] == [False, True]
    # With the method's own inference settings, the protocol's row is the one that scores with them.
    with_inference = _config(method_train={}, method_inference={"irvs": dict(ROWS[2].sampler)})
    again = run_ablation(with_inference, [(spec, path)], work, rows=ROWS[::2], command="c")
    assert [r["is_protocol"] for r in again["rows"]] == [False, True]
    results = {"config": config.to_dict(), "machine": "m", "rows": [], "datasets": {}, "command": "c"}
    page = write_doc(results, tmp_path / "robotic.md", command="c", ablation=out).read_text()
    assert "**2-step chains** (the protocol's IRvS settings)" in page and "IRvS's own settings" in page


def test_a_row_may_train_another_method_at_that_methods_protocol_settings(tmp_path, data) -> None:
    work = tmp_path / "work"
    config = _config(method_train={})
    spec, path = data
    rows = (
        AblationRow("IBC", "IBC as the protocol has it", etas=(0.0,), algo="ibc"),
        AblationRow("IBC, 2 steps", "IBC with 2-step chains", train=ROWS[1].train, etas=(0.0,), algo="ibc"),
    )
    out = run_ablation(config, [(spec, path)], work, rows=rows, command="c")
    ibc, changed = out["rows"]
    assert [r["algo"] for r in out["rows"]] == ["ibc", "ibc"]
    assert [r["is_protocol"] for r in out["rows"]] == [True, False]
    # The row's fit is IBC's own protocol fit, not an IRvS one.
    protocol = fit_cached(config, spec.name, path, "ibc", config.selection_seed, work)
    assert (work / ibc["run_dir"]).resolve() == type(work)(protocol["run_dir"]).resolve()
    assert changed["run_dir"] != ibc["run_dir"]
    text = "\n".join(ablation_section(json.loads(json.dumps(out))))
    assert "**IBC** (the protocol's IBC settings)" in text


def test_return_conditioned_methods_scale_g_by_percentiles(data) -> None:
    _, path = data
    config = _config()
    for algo in ("irvs", "rvs"):
        assert config.train_config(algo, path, 0).data.return_scaling == "percentile"
    for algo in ("ibc", "bc"):
        assert config.train_config(algo, path, 0).data.return_scaling == "minmax"
        assert config.train_config(algo, path, 0).to_dict() == config.shared_config(algo, path, 0).to_dict()


def test_a_dataset_kinds_own_settings_reach_only_its_datasets_and_the_page(data, tmp_path) -> None:
    spec, path = data
    kind = {"pointmaze": {"irvs": {"data": {"return_definition": "cumulative"}}}}
    config = _config(kind_train=kind)
    assert config.kind_of(spec.name) == "pointmaze" and config.kind_of("elsewhere") is None
    assert config.train_config("irvs", path, 0, "pointmaze").data.return_definition == "cumulative"
    # The method's own settings stay under the kind's, other kinds and other methods are untouched.
    assert config.train_config("irvs", path, 0, "pointmaze").data.return_scaling == "percentile"
    assert config.train_config("irvs", path, 0, "kitchen").data.return_definition == "average"
    assert config.train_config("rvs", path, 0, "pointmaze").data.return_definition == "average"
    # The protocol's own: IRvS's counter-example chains are 3 steps on PointMaze and 10 on the kitchen.
    protocol = RoboticConfig()
    assert protocol.train_config("irvs", path, 0, "pointmaze").ebm.train_sampler.steps == 3
    assert protocol.train_config("irvs", path, 0, "kitchen").ebm.train_sampler.steps == 10
    # The protocol's fit of the dataset is trained with them.
    fit = fit_cached(config, spec.name, path, "irvs", config.selection_seed, tmp_path)
    saved = json.loads((Path(fit["run_dir"]) / "at-1" / "config.json").read_text())
    assert saved["data"]["return_definition"] == "cumulative"
    results = {"config": config.to_dict(), "machine": "m", "rows": [], "datasets": {}, "command": "c"}
    page = write_doc(results, tmp_path / "robotic.md", command="c").read_text()
    assert "IRvS's own settings on the pointmaze datasets" in page and '"cumulative"' in page


def test_a_set_on_several_seeds_with_a_budget_row_paths_and_plots(tmp_path, data) -> None:
    """A set over the protocol's IRvS settings on two selection-only seeds, in two processes: the inference row
    scores the protocol row's fits (each trained once), the budget row trains for twice the CPU seconds and is
    scored at its saved half too, every evaluation keeps its paths and says what its episodes did."""
    work = tmp_path / "work"
    config = _config(curve_fractions=(0.5,), method_inference={"irvs": {"num_samples": 4}}, jobs=2)
    spec, path = data
    rows = (
        AblationRow("protocol", "the protocol's"),
        AblationRow("inference 3 steps", "3 inference steps", sampler={"steps": 3}),
        AblationRow("2x budget", "twice the budget", budget=2.0, fractions=(0.5,), seeds=(101,)),
    )
    chosen = AblationSet(
        "a test", rows, (spec.name,), seeds=(100, 101), base="protocol", paths=True, plots=("protocol",)
    )
    out = run_ablation(config, [(spec, path)], work, ablation=chosen, command="c")
    assert [(r["name"], r["seed"]) for r in out["rows"]] == [
        ("protocol", 100),
        ("protocol", 101),
        ("inference 3 steps", 100),
        ("inference 3 steps", 101),
        ("2x budget", 101),
    ]
    protocol, inference, budget = out["rows"][:2], out["rows"][2:4], out["rows"][4]
    assert [r["is_protocol"] for r in out["rows"]] == [True, True, False, False, False]
    # The protocol's inference settings are the base's; the row's own go over them.
    assert (
        inference[0]["run_dir"] == protocol[0]["run_dir"]
        and inference[1]["run_dir"] == protocol[1]["run_dir"]
    )
    assert protocol[0]["run_dir"] != protocol[1]["run_dir"]
    assert budget["budget_cpu_seconds"] == 0.6 and budget["run_dir"] != protocol[1]["run_dir"]
    (half,) = budget["points"]
    assert (
        half["fraction"] == 0.5
        and half["steps"] < budget["steps"]
        and set(half["selection_returns"]) == {"3"}
    )
    for row in out["rows"]:
        assert sum(row["outcomes"]["3"].values()) == 2 and set(row["outcomes"]["3"]) == set(OUTCOMES)
    evals = [json.loads(f.read_text()) for f in (work / "evals").iterdir()]
    assert all(len(e["paths"]) == 2 and len(e["paths"][0][0]) == 2 for e in evals)
    # Replayed with its actions kept, an evaluation gives the same episodes.
    run = work / protocol[0]["run_dir"] / "at-1"
    record = replay(run, eta=3.0, sampler={"num_samples": 4}, episodes=2, seed=SELECTION_SEED_BASE)
    assert record["returns"] == protocol[0]["episode_returns"]["3"] and record["actions"].shape[1:] == (2, 2)
    maze = episode_maze(spec, config)
    lines = episode_actions(record, maze)
    assert [line["outcome"] for line in lines] == [o["outcome"] for o in episode_outcomes(record, maze)]
    assert all(line["action_size"] >= 0 and -1 <= line["g_hat"] <= 1 for line in lines)
    (png,) = plot_set_paths(config, [(spec, path)], work, chosen, tmp_path / "docs")
    assert png.name == "pm-tiny-protocol-paths.png" and png.stat().st_size > 0
    text = "\n".join(ablation_section(json.loads(json.dumps(out))))
    assert "selection-only training seeds 100, 101" in text and "seeds' returns at the best" in text
    assert "Rows scored along their budget" in text
    # Nothing is trained or rolled out again.
    again = run_ablation(replace(config, jobs=1), [(spec, path)], work, ablation=chosen, command="c")
    assert again["rows"] == out["rows"]


def test_a_row_scores_only_saved_fractions(tmp_path, data) -> None:
    spec, path = data
    row = AblationRow("early", "scored early", fractions=(0.25,))
    with pytest.raises(ValueError, match=r"scores fractions \[0.25\] that fits do not save"):
        run_ablation(_config(), [(spec, path)], tmp_path, ablation=AblationSet("t", (row,), (spec.name,)))
    with pytest.raises(ValueError, match="budget must be > 0"):
        AblationRow("none", "no budget", budget=0.0)
    with pytest.raises(ValueError, match="base must be one of shared, protocol"):
        AblationSet("t", (row,), (spec.name,), base="other")
