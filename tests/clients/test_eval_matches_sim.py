"""`trainer eval` is one more client: on a FrankaKitchen run it reports, episode for episode, the success and
return that `irvs-sim` reports against irvs-service serving the same run's export, for the same seeds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.clients.conftest import start_service
from tests.conftest import TINY_OVERRIDES

EPISODES, SEED = 2, 4


@pytest.fixture(scope="module")
def kitchen_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(run folder, exported model) of a tiny BC run on one scripted kitchen episode. BC is deterministic, so the
    torch policy and the exported graph act alike and the two rollouts must meet step for step."""
    from trainer.config import merge, preset
    from trainer.datagen.kitchen import generate_kitchen
    from trainer.export import export_run
    from trainer.fit import fit

    root = tmp_path_factory.mktemp("kitchen_run")
    dataset = generate_kitchen(str(root / "data"), variant="complete", episodes=1, seed=0, progress=False)
    overrides = json.loads(json.dumps(TINY_OVERRIDES))
    overrides.update(algo="bc", dataset=str(dataset))
    fit(merge(preset("cpu"), overrides), root / "run", progress=False)
    return root / "run", export_run(root / "run", root / "kitchen.onnx")


def test_trainer_eval_reports_what_irvs_sim_reports(kitchen_run: tuple[Path, Path], tmp_path: Path) -> None:
    from clients.sim_cli import main as sim_main
    from trainer.cli import main as trainer_main

    run, model = kitchen_run
    seeds = ["--episodes", str(EPISODES), "--seed", str(SEED)]
    assert trainer_main(["eval", str(run), *seeds, "--out", str(tmp_path / "eval.json"), "--quiet"]) == 0
    with start_service(model, tmp_path, name="kitchen") as service:
        sim_out = tmp_path / "sim.json"
        assert sim_main(["--server", service.url, *seeds, "--out", str(sim_out), "--quiet"]) == 0
    trainer_report = json.loads((tmp_path / "eval.json").read_text())
    sim_report = json.loads(sim_out.read_text())
    from trainer.datagen.kitchen import ENV_ID

    assert trainer_report["env_id"] == sim_report["env_id"] == ENV_ID
    for mine, theirs in zip(trainer_report["results"], sim_report["results"], strict=True):
        assert (mine["seed"], mine["steps"], mine["success"]) == (
            theirs["seed"],
            theirs["steps"],
            theirs["success"],
        )
        np.testing.assert_allclose(mine["total_return"], theirs["total_return"], atol=1e-9)
    assert trainer_report["success_rate"] == sim_report["success_rate"]
    assert trainer_report["mean_return"] == pytest.approx(sim_report["mean_return"])
    assert trainer_report["normalized_score"] == pytest.approx(sim_report["normalized_score"])
