"""The committed result pages re-render from their committed JSON (what `--doc-only` does), so a change to a
report that no longer reads an older JSON fails here rather than on a user's `--doc-only`."""

from __future__ import annotations

import shutil
from pathlib import Path

from trainer.cli import main

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"


def test_robotic_page_rerenders_from_the_committed_json(tmp_path) -> None:
    docs = tmp_path / "results"
    shutil.copytree(RESULTS, docs)
    assert main(["reproduce", "robotic", "--docs", str(docs), "--doc-only"]) == 0
    assert (docs / "robotic.md").read_text() == (RESULTS / "robotic.md").read_text()
