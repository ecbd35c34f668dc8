"""The long kitchen-model run end to end at a tiny size: data, fit, selection, test, export, page; then cached."""

import json

import onnx

from trainer.experiments.kitchen_model import KITCHEN_MODEL_TEST_BASE, KitchenModelConfig, run_kitchen_model
from trainer.experiments.robotic.configuration import SELECTION_SEED_BASE, DatasetSpec


def test_a_tiny_kitchen_model_run_is_chosen_on_selection_episodes_and_exported(tmp_path):
    cfg = KitchenModelConfig(
        dataset=DatasetSpec("kitchen-partial", "kitchen", "partial", 3),
        cpu_hours=4 / 3600,
        snapshots=(0.5, 1.0),
        eta_grid=(0.0, 1.0),
        selection_episodes=2,
        test_episodes=2,
        train_overrides={"network": {"width": 16, "depth": 2}, "ebm": {"train_sampler": {"steps": 2}}},
        inference={"num_samples": 4, "steps": 2},
    )
    out = tmp_path / "kitchen.onnx"
    results = run_kitchen_model(
        cfg, tmp_path / "work", tmp_path / "docs", out, "trainer reproduce kitchen-model"
    )
    table = results["selection"]["table"]
    assert [row["fraction"] for row in table] == [0.5, 1.0]
    assert all(set(row["means"]) == {"0.0", "1.0"} for row in table)
    best = max(table, key=lambda row: max(row["means"].values()))
    assert results["selection"]["fraction"] == best["fraction"]
    assert results["test"]["env_seeds"] == [KITCHEN_MODEL_TEST_BASE, KITCHEN_MODEL_TEST_BASE + 1]
    assert KITCHEN_MODEL_TEST_BASE + 2 <= SELECTION_SEED_BASE
    assert sum(results["test"]["tasks_histogram"]) == 2
    card = json.loads({p.key: p.value for p in onnx.load(str(out)).metadata_props}["irvs"])
    assert card["algorithm"] == "irvs"
    assert card["evaluation"]["test_return"] == results["test"]["mean_tasks"]
    assert card["evaluation"]["eta_inv"] == results["selection"]["eta_inv"]
    page = (tmp_path / "docs" / "kitchen-model.md").read_text()
    assert "trainer reproduce kitchen-model" in page and "tasks per episode" in page
    assert (tmp_path / "docs" / "kitchen-model" / "selection.png").stat().st_size > 0
    # A second call finds the fit and every evaluation in the cache.
    again = run_kitchen_model(
        cfg, tmp_path / "work", tmp_path / "docs", None, "trainer reproduce kitchen-model"
    )
    assert again["test"] == results["test"] and again["fit"] == results["fit"]
