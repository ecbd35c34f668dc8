"""The committed result pages re-render from their committed JSON (what `--doc-only` does), so a change to a
report that no longer reads an older JSON fails here rather than on a user's `--doc-only`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from trainer.cli import main
from trainer.experiments.kitchen_learnability_report import FOLDER, PAGE, write_page

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"


def test_robotic_page_rerenders_from_the_committed_json(tmp_path) -> None:
    docs = tmp_path / "results"
    shutil.copytree(RESULTS, docs)
    assert main(["reproduce", "robotic", "--docs", str(docs), "--doc-only"]) == 0
    assert (docs / "robotic.md").read_text() == (RESULTS / "robotic.md").read_text()


def test_kitchen_data_page_rerenders_from_the_committed_json(tmp_path) -> None:
    docs = tmp_path / "results"
    shutil.copytree(RESULTS / FOLDER, docs / FOLDER)
    saved = sorted((docs / FOLDER).glob("*.json"))
    write_page(json.loads(saved[0].read_text()), docs)
    assert (docs / PAGE).read_text() == (RESULTS / PAGE).read_text()
    # Saving a result again writes it under the same name: no run is counted twice.
    assert sorted(p.name for p in (docs / FOLDER).glob("*.json")) == [p.name for p in saved]
