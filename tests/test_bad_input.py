"""Every command against a table of bad inputs, as a new user types them: `trainer`, `irvs-service` and `irvs-sim`
run as processes, and each row must exit 2 with one line on stderr that names what to fix (no traceback).

The command-line edges of issue 36's item 10, each with its check: an unknown --env (irvs-sim, trainer eval), a
Zenoh endpoint without its protocol (irvs-sim --zenoh, irvs-service --zenoh-listen), a --server URL that is not the
service's base (at once, not after --wait), --resume and a fresh start on a run stopped before its first
checkpoint (both point to --force), a failed fit leaving no empty --out: rows of the table below; no access line
per request: `test_the_service_logs_no_line_per_request` here; the README's /act example in distribution:
tests/test_readme.py; an empty body's message names the field: tests/service/test_http.py; a deadline refusal names
the request's own first step: tests/service/test_batcher.py; no absolute dataset path in a card:
tests/trainer/test_export.py.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.service.conftest import live_server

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
    # Paths that must not exist afterwards.
    absent: tuple[str, ...] = ()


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
        "zenoh listen endpoint without its protocol",
        "irvs-service",
        ("--model", "{model}", "--zenoh-listen", "127.0.0.1:7447"),
        "write tcp/127.0.0.1:7447",
    ),
    Row(
        "zenoh endpoint without its protocol from the environment",
        "irvs-service",
        ("--model", "{model}"),
        "write tcp/127.0.0.1:7447",
        env={"IRVS_ZENOH_CONNECT": "127.0.0.1:7447"},
    ),
    Row(
        "zenoh endpoint with an unknown protocol",
        "irvs-service",
        ("--model", "{model}", "--zenoh-connect", "tpc/127.0.0.1:7447"),
        "protocol 'tpc'",
    ),
    Row(
        "zenoh endpoint with a port out of range",
        "irvs-service",
        ("--model", "{model}", "--zenoh-listen", "tcp/127.0.0.1:99999"),
        "port from 0 to 65535",
    ),
    Row(
        "sim: unknown environment",
        "irvs-sim",
        ("--server", "{server}", "--env", "NoSuchEnv-v0", "--episodes", "1"),
        "unknown environment 'NoSuchEnv-v0'",
    ),
    Row(
        "sim: zenoh endpoint without its protocol",
        "irvs-sim",
        ("--zenoh", "127.0.0.1:7447", "--name", "m"),
        "write tcp/127.0.0.1:7447",
    ),
    Row(
        "sim: the /act URL for the service's base URL",
        "irvs-sim",
        ("--server", "{server}/act", "--wait", "600", "--episodes", "1"),  # a wait would end at the limit
        "try {server}",
    ),
    Row(
        "eval: unknown environment",
        "trainer",
        ("eval", "{run}", "--env", "NoSuchEnv-v0", "--episodes", "1"),
        "unknown environment 'NoSuchEnv-v0'",
    ),
    Row(
        "fit --resume on a run stopped before its first checkpoint",
        "trainer",
        ("fit", "--algo", "bc", "--dataset", "{dataset}", "--out", "{stopped}", "--resume"),
        "start it afresh with --force",
    ),
    Row(
        "fit on a run stopped before its first checkpoint",
        "trainer",
        ("fit", "--algo", "bc", "--dataset", "{dataset}", "--out", "{stopped}"),
        "pass --force to start it afresh",
    ),
    Row(
        "fit on a dataset that does not exist leaves no --out",
        "trainer",
        ("fit", "--algo", "bc", "--dataset", "{tmp}/no-such-dataset", "--out", "{tmp}/new-run"),
        "no-such-dataset",
        absent=("{tmp}/new-run",),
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


@pytest.fixture(scope="module")
def server(tiny_models: dict[str, Path]) -> Iterator[str]:
    with live_server(tiny_models["irvs"]) as live:
        yield live.url


def _stopped_run(run: Path, folder: Path) -> Path:
    """What `trainer fit` leaves when it is stopped before its first checkpoint: its config, dataset record and
    the first metrics line, no checkpoint."""
    folder.mkdir()
    for name in ("config.json", "dataset.json"):
        shutil.copy(run / name, folder / name)
    (folder / "metrics.jsonl").write_text((run / "metrics.jsonl").read_text().splitlines()[0] + "\n")
    return folder


@pytest.mark.parametrize("row", ROWS, ids=[row.case for row in ROWS])
def test_bad_input_exits_2_with_one_line(
    row: Row,
    tiny_models: dict[str, Path],
    tiny_runs: dict[str, Path],
    tiny_dataset: Path,
    server: str,
    tmp_path: Path,
) -> None:
    values = {
        "model": str(tiny_models["irvs"]),
        "run": str(tiny_runs["bc"]),
        "dataset": str(tiny_dataset),
        "server": server,
        "tmp": str(tmp_path),
        "stopped": str(tmp_path / "stopped"),
    }
    if "{stopped}" in row.args:
        _stopped_run(tiny_runs["bc"], tmp_path / "stopped")
    args = [arg.format(**values) for arg in row.args]
    done = run(row.command, args, row.env, cwd=tmp_path)
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert done.returncode == 2, (done.returncode, done.stderr[-3000:])
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr[-3000:]
    assert row.says.format(**values) in lines[0], lines[0]
    assert len(lines[0]) < 400, lines[0]
    for path in row.absent:
        assert not Path(path.format(**values)).exists(), path


def test_the_service_logs_no_line_per_request(tiny_models: dict[str, Path]) -> None:
    """A service started in the background of the terminal a client prints its table in (the README's Serve and
    Clients blocks) adds nothing per request; --access-log asks for uvicorn's line each."""
    import signal

    from tests.loopback import loopback_client
    from tests.service.conftest import free_port
    from tests.service.test_cli import _start, _wait_ready

    for flags, lines in (((), 0), (("--access-log",), 5)):
        port = free_port()
        proc = _start("--model", str(tiny_models["irvs"]), "--port", str(port), "--no-zenoh", *flags)
        try:
            url = f"http://127.0.0.1:{port}"
            _wait_ready(proc, url)
            with loopback_client(base_url=url) as client:
                for _ in range(5):
                    assert client.post("/act", json={"observations": [[0.0, 0.0]]}).status_code == 200
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=LIMIT_S)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == 0, err[-2000:]
        assert f"{out}\n{err}".count("POST /act") == lines, (out[-2000:], err[-2000:])
