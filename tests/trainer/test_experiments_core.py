"""The experiments core: a fit cached by its config (reused, resumed, never confused with another config), the
sweep, results beside (never over) the full protocol's for --quick.."""

from __future__ import annotations

import json
import math
import operator

import pytest

from trainer.config import PLACEMENT_KEYS, merge, preset
from trainer.experiments.core import (
    Sweep,
    Task,
    cached_fit,
    config_key,
    is_finished,
    load_results,
    payload_key,
    results_dir,
    run_dir_for,
    run_graph,
    save_results,
)


def _config(dataset, **changes):
    base = {
        "algo": "bc",
        "dataset": str(dataset),
        "threads": 1,
        "log_every": 5,
        "network": {"width": 8, "depth": 2},
        "optim": {"batch_size": 16, "steps": 6},
    }
    base.update(changes)
    return merge(preset("cpu"), base)


def test_a_fit_is_cached_by_its_config_and_resumed(tiny_dataset, tmp_path):
    config = _config(tiny_dataset)
    run_dir = run_dir_for(config, tmp_path, "tiny")
    assert run_dir == run_dir_for(_config(tiny_dataset), tmp_path, "tiny")
    assert config_key(config, tmp_path) != config_key(_config(tiny_dataset, seed=1), tmp_path)
    first = cached_fit(config, run_dir)
    assert is_finished(run_dir, config) and first["cpu_seconds"] > 0
    mtime = (run_dir / "checkpoint.pt").stat().st_mtime_ns
    assert cached_fit(config, run_dir) == first
    assert (run_dir / "checkpoint.pt").stat().st_mtime_ns == mtime
    # More steps of the same config continue the run from its checkpoint.
    longer = _config(tiny_dataset, optim={"batch_size": 16, "steps": 9})
    assert not is_finished(run_dir, longer)
    cached_fit(longer, run_dir)
    assert is_finished(run_dir, longer)
    steps = [json.loads(line)["step"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert steps == [0, 5, 6, 9]  # step 0: the untrained net's learning check (trainer/summary.py)


def test_sweep_trains_only_what_is_missing(tiny_dataset, tmp_path):
    sweep = Sweep(tmp_path, jobs=1)
    configs = [(_config(tiny_dataset, seed=s), "tiny") for s in (0, 1)]
    sweep.train(configs[:1])
    done = sweep.run_dir(*configs[0])
    mtime = (done / "checkpoint.pt").stat().st_mtime_ns
    sweep.train(configs)
    assert (done / "checkpoint.pt").stat().st_mtime_ns == mtime
    assert is_finished(sweep.run_dir(*configs[1]), configs[1][0])


def test_quick_results_go_beside_the_full_ones(tmp_path):
    full, quick = results_dir(tmp_path, quick=False), results_dir(tmp_path, quick=True)
    assert quick.parent == full and quick != full
    save_results(full / "x.json", {"protocol": "full"})
    save_results(quick / "x.json", {"protocol": "quick"})
    assert load_results(full, ["x", "y"]) == {"x": {"protocol": "full"}}
    assert load_results(quick, ["x"]) == {"x": {"protocol": "quick"}}


def test_the_same_dataset_by_another_path_is_the_same_run(tiny_dataset, tmp_path):
    link = tmp_path / "data-link"
    link.symlink_to(tiny_dataset)
    config = _config(tiny_dataset)
    run_dir = run_dir_for(config, tmp_path, "tiny")
    cached_fit(config, run_dir)
    mtime = (run_dir / "checkpoint.pt").stat().st_mtime_ns
    via_link = _config(link)
    assert is_finished(run_dir, via_link)
    cached_fit(via_link, run_dir)
    assert (run_dir / "checkpoint.pt").stat().st_mtime_ns == mtime
    # More steps through the other path resume the run instead of starting it again.
    cached_fit(_config(link, optim={"batch_size": 16, "steps": 9}), run_dir)
    steps = [json.loads(line)["step"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert steps.count(5) == 1 and steps[-2:] == [6, 9]


def test_a_field_added_later_keeps_old_keys_at_its_old_value(tmp_path):
    # Runs keyed before `network.activation` existed had ReLU nets: at "relu" the key is the old one.
    config = _config(tmp_path / "data")
    old = {k: v for k, v in config.to_dict().items() if k not in PLACEMENT_KEYS}
    del old["network"]["activation"]
    assert config_key(config, tmp_path) == payload_key({**old, "dataset": "data"})
    silu = _config(tmp_path / "data", network={"width": 8, "depth": 2, "activation": "silu"})
    assert config_key(silu, tmp_path) != config_key(config, tmp_path)


def _graph(log: list) -> list[Task]:
    """a -> (b, c); b -> d: what a task's `then` returns starts once that task is done."""

    def then(name: str, follow: list[Task]):
        def after(result):
            log.append((name, result))
            return follow

        return after

    d = Task(operator.mul, (4, 5), then("d", []))
    b = Task(operator.add, (2, 3), then("b", [d]))
    c = Task(operator.sub, (9, 1), then("c", []))
    return [Task(operator.pow, (2, 3), then("a", [b, c]))]


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_task_graph_runs_follow_ups_after_what_they_need(jobs):
    log: list = []
    run_graph(_graph(log), jobs)
    assert sorted(log) == [("a", 8), ("b", 5), ("c", 8), ("d", 20)]
    # Every follow-up comes after the task that released it.
    order = [name for name, _ in log]
    assert order[0] == "a" and order.index("b") < order.index("d")


@pytest.mark.parametrize("jobs", [1, 2])
def test_the_costliest_ready_task_starts_first(jobs):
    log: list = []

    def then(name: str, follow: list[Task]):
        def after(result):
            log.append(name)
            return follow

        return after

    # "small" releases "big" (cost 9), which then outranks "mid" (cost 3) that was ready before it.
    big = Task(operator.add, (1, 1), then("big", []), cost=9.0)
    tasks = [
        Task(operator.add, (1, 2), then("small", [big]), cost=5.0),
        Task(operator.add, (1, 3), then("mid", []), cost=3.0),
        Task(operator.add, (1, 4), then("tiny", []), cost=1.0),
    ]
    run_graph(tasks, jobs)
    if jobs == 1:
        assert log == ["small", "big", "mid", "tiny"]
    else:
        # Two at a time ("small" and "mid" first): every follow-up still comes after what released it.
        assert sorted(log) == ["big", "mid", "small", "tiny"] and log.index("small") < log.index("big")


def test_a_failing_task_stops_the_graph_and_raises():
    log: list = []

    def never(result):
        log.append(result)
        return []

    tasks = [Task(math.sqrt, (-1.0,), never)]
    with pytest.raises(ValueError, match="math domain error"):
        run_graph(tasks, 2)
    assert log == []
