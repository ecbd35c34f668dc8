"""Every command against a table of bad inputs, as a new user types them: `trainer`, `irvs-service` and `irvs-sim`
run as processes, and each row must exit 2 with one line on stderr that names what to fix (no traceback)."""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = {"trainer": "trainer.cli", "irvs-service": "service.cli", "irvs-sim": "clients.sim_cli"}
# A hang guard only: every row answers in seconds on an idle machine.
LIMIT_S = 120


@dataclass(frozen=True)
class Row:
    # What the row stands for (the test's id).
    case: str
    command: str
    # Arguments; "{model}" is the tiny IRvS model, "{tmp}" the test's own folder.
    args: tuple[str, ...]
    # A fragment the one line must hold.
    says: str
    env: dict[str, str] = field(default_factory=dict)


ROWS = [
    Row("empty api key", "irvs-service", ("--model", "{model}", "--no-zenoh", "--api-key", ""), "--api-key"),
    Row(
        "empty api key from the environment",
        "irvs-service",
        ("--model", "{model}", "--no-zenoh"),
        "--api-key",
        env={"IRVS_API_KEY": ""},
    ),
    Row(
        "blank api key", "irvs-service", ("--model", "{model}", "--no-zenoh", "--api-key", "  "), "--api-key"
    ),
]


def run(command: str, args: list[str], env: dict[str, str] | None = None, cwd: Path = ROOT):
    return subprocess.run(
        [sys.executable, "-m", COMMANDS[command], *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=LIMIT_S,
        env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})},
    )


@pytest.mark.parametrize("row", ROWS, ids=[row.case for row in ROWS])
def test_bad_input_exits_2_with_one_line(row: Row, tiny_models: dict[str, Path], tmp_path: Path) -> None:
    values = {"model": str(tiny_models["irvs"]), "tmp": str(tmp_path)}
    args = [arg.format(**values) for arg in row.args]
    done = run(row.command, args, row.env, cwd=tmp_path)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode == 2, (done.returncode, done.stderr[-3000:])
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr[-3000:]
    assert row.says in lines[0], lines[0]
    assert len(lines[0]) < 400, lines[0]
