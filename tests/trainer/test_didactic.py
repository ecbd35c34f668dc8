"""`trainer reproduce didactic` end to end on a small dataset: cached run, results JSON, --quick beside the full
results, and --doc-only re-rendering the page from the JSON alone."""

from __future__ import annotations

import json

from trainer.cli import main
from trainer.experiments.core import results_dir
from trainer.experiments.didactic.configuration import DidacticConfig
from trainer.experiments.didactic.protocol import run_didactic


def test_didactic_pipeline_caches_its_run_and_renders_from_results(tmp_path):
    # A small net and short chains: the pipeline (cache, JSON, pages) is under test here, not the figures.
    small = {"optim": {"steps": 12}, "network": {"width": 32}, "inference": {"steps": 5, "num_samples": 8}}
    config = DidacticConfig(episodes=40, rollouts=6, train_overrides=small)
    before = config.train_config("x").to_dict()
    docs = tmp_path / "docs" / "didactic"
    results = run_didactic(
        tmp_path / "work", docs, config, progress=False, command="trainer reproduce didactic -x"
    )
    # The caller's config is unchanged, and the run used exactly the config it names.
    assert config.train_config("x").to_dict() == before
    assert results["config"]["train"]["optim"]["steps"] == 12
    assert [(s["eta_inv"], s["select"]) for s in results["settings"]] == [
        (0.0, "sample"),
        (0.0, "softmax"),
        (5.0, "argmin"),
    ]
    assert len({s["figure"] for s in results["settings"]}) == 3
    assert -1.0 <= results["diagnostics"]["return_agreement"]["correlation"] <= 1.0
    checkpoints = list((tmp_path / "work" / "runs").glob("*/*/checkpoint.pt"))
    assert len(checkpoints) == 1
    mtime = checkpoints[0].stat().st_mtime_ns
    # --quick's folder: the same run (not retrained), its results beside the full ones, which stay as they were.
    full_json = (docs / "didactic.json").read_text()
    run_didactic(
        tmp_path / "work", results_dir(docs, quick=True), config, progress=False, command="q --quick"
    )
    assert checkpoints[0].stat().st_mtime_ns == mtime
    assert (docs / "didactic.json").read_text() == full_json
    assert json.loads((docs / "quick" / "didactic.json").read_text())["command"] == "q --quick"
    # --doc-only renders the page from the JSON files only.
    page = tmp_path / "docs" / "didactic.md"
    assert not page.exists()
    assert main(["reproduce", "didactic", "--docs", str(tmp_path / "docs"), "--doc-only"]) == 0
    text = page.read_text()
    assert "`trainer reproduce didactic -x`" in text and "## The --quick variant" in text
    assert "$" not in text.replace("$$", "")
