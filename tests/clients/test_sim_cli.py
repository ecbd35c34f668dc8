"""`irvs-sim` end to end: didactic episodes over HTTP and over Zenoh against a real service, same seeds, same
episodes."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from clients.sim_cli import build_parser, main
from tests.clients.conftest import RunningService, free_port, start_service

EPISODES = 3


def _run(tmp_path: Path, name: str, *args: str) -> dict:
    out = tmp_path / f"{name}.json"
    code = main([*args, "--episodes", str(EPISODES), "--seed", "3", "--out", str(out), "--quiet"])
    assert code == 0
    return json.loads(out.read_text())


def test_episodes_over_http_and_zenoh_are_the_same(
    service: RunningService, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    http = _run(tmp_path, "http", "--server", service.url, "--plot", str(tmp_path / "paths.png"))
    printed = capsys.readouterr().out
    assert "irvs/FourGoalRoom-v0 via http (tiny)" in printed and "success" in printed
    assert (tmp_path / "paths.png").stat().st_size > 1000
    zenoh_args = ("--zenoh", service.zenoh, "--name", service.name)
    stream = _run(tmp_path, "stream", *zenoh_args, "--card", f"{service.url}/v1/model")
    query = _run(tmp_path, "query", *zenoh_args, "--mode", "query", "--env", "irvs/FourGoalRoom-v0")
    assert http["episodes"] == EPISODES and len(http["results"]) == EPISODES
    assert (http["transport"], stream["transport"], query["transport"]) == (
        "http",
        "zenoh-stream",
        "zenoh-query",
    )
    for report in (stream, query):
        for mine, theirs in zip(report["results"], http["results"], strict=True):
            assert (mine["total_return"], mine["steps"], mine["success"]) == (
                theirs["total_return"],
                theirs["steps"],
                theirs["success"],
            )
    assert all(1 <= r["steps"] <= 50 and r["latency_p50_ms"] > 0 for r in http["results"])


def test_errors_are_one_line_and_a_nonzero_exit(
    service: RunningService, capsys: pytest.CaptureFixture
) -> None:
    assert main(["--zenoh", service.zenoh]) == 2
    assert "--zenoh needs --model" in capsys.readouterr().err
    assert main(["--server", service.url, "--env", "PointMaze_UMaze-v3", "--episodes", "1", "--quiet"]) == 2
    assert "records no obs_keys" in capsys.readouterr().err
    assert main(["--server", f"http://127.0.0.1:{free_port()}", "--quiet", "--wait", "0"]) == 1
    assert "is irvs-service running there?" in capsys.readouterr().err
    assert main(["--server", service.url, "--env", "Pendulum-v1", "--episodes", "1", "--quiet"]) == 2
    assert "expects obs_dim 2" in capsys.readouterr().err


def _elapsed(cmd: list[str]) -> tuple[int, float, str]:
    start = time.monotonic()
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    return done.returncode, time.monotonic() - start, done.stderr


@pytest.mark.parametrize(
    "where",
    [["--server", "http://127.0.0.1:{port}"], ["--zenoh", "tcp/127.0.0.1:{port}", "--name", "nobody"]],
    ids=["http", "zenoh"],
)
def test_against_nothing_it_waits_then_exits_nonzero(where: list[str]) -> None:
    """`irvs-sim --wait W` with no service: waits W seconds, then one line and exit 1, over both transports (a
    Zenoh session left open would keep the process alive for ever)."""
    wait = 2.0
    target = [part.format(port=free_port()) for part in where]
    code, elapsed, err = _elapsed([sys.executable, "-m", "clients.sim_cli", *target, "--wait", str(wait)])
    assert code == 1, err
    assert "irvs-sim: error:" in err and f"within {wait:g} s" in err and len(err.strip().splitlines()) == 1
    # It waited the whole W (a process cannot finish a wait early however fast the machine); that it then exits
    # at all is what the subprocess timeout checks (a hang, not a slow start, fails it).
    assert elapsed >= wait


def test_it_waits_for_a_service_that_starts_later(tiny_models: dict[str, Path], tmp_path: Path) -> None:
    """The README's `irvs-service ... &` then `irvs-sim` at once: the client is up first and waits."""
    port, zport = free_port(), free_port()
    clients = {
        "http": ["--server", f"http://127.0.0.1:{port}"],
        "zenoh": ["--zenoh", f"tcp/127.0.0.1:{zport}", "--name", "tiny"],
    }
    procs = {
        name: subprocess.Popen(
            [
                sys.executable,
                "-m",
                "clients.sim_cli",
                *args,
                "--episodes",
                "1",
                "--quiet",
                "--wait",
                "240",
                "--out",
                str(tmp_path / f"{name}.json"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name, args in clients.items()
    }
    try:
        # Started only once both clients are running (and waiting): nothing listens on either port before.
        assert all(p.poll() is None for p in procs.values())
        with start_service(tiny_models["irvs"], tmp_path, port=port, zport=zport):
            outcomes = {name: p.communicate(timeout=240) for name, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    for name, p in procs.items():
        assert p.returncode == 0, outcomes[name][1]
        assert json.loads((tmp_path / f"{name}.json").read_text())["episodes"] == 1


def test_reports_never_overwrite_an_earlier_one_unannounced(
    service: RunningService, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.chdir(tmp_path)
    run = ["--server", service.url, "--episodes", "1", "--quiet"]
    assert main(run) == 0 and main(run) == 0
    printed = capsys.readouterr().out
    assert "report: sim-report.json" in printed and "report: sim-report-2.json" in printed
    first = json.loads((tmp_path / "sim-report.json").read_text())
    assert first["episodes"] == 1 and (tmp_path / "sim-report-2.json").exists()
    # An explicit --out replaces its file, and says so.
    assert main([*run, "--out", "sim-report.json"]) == 0
    assert "report: sim-report.json (replaced the earlier file)" in capsys.readouterr().out
    assert "never over an earlier one" in build_parser().format_help().replace("\n", " ")


def test_a_refused_key_says_how_to_pass_one(
    busy_service: RunningService, capsys: pytest.CaptureFixture
) -> None:
    assert main(["--server", busy_service.url, "--episodes", "1", "--quiet", "--wait", "5"]) == 1
    err = capsys.readouterr().err
    assert "401" in err and "--api-key" in err and "IRVS_API_KEY" in err


def test_zenoh_login_with_the_api_key(
    tiny_models: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    """A service that requires a Zenoh login (the image's --zenoh-require-login with an API key): irvs-sim
    without credentials finds no service; with --zenoh-user irvs and the key it runs its episodes."""
    with start_service(
        tiny_models["irvs"], tmp_path, "--api-key", "s3cret", "--zenoh-require-login"
    ) as running:
        zenoh = ["--zenoh", running.zenoh, "--name", running.name, "--episodes", "1", "--quiet"]
        assert main([*zenoh, "--wait", "3", "--out", str(tmp_path / "refused.json")]) == 1
        capsys.readouterr()
        assert main([*zenoh, "--zenoh-user", "irvs", "--api-key", "wrong", "--wait", "3"]) == 1
        out = tmp_path / "in.json"
        assert (
            main([*zenoh, "--zenoh-user", "irvs", "--api-key", "s3cret", "--wait", "60", "--out", str(out)])
            == 0
        )
        assert json.loads(out.read_text())["episodes"] == 1
    assert main(["--zenoh", "tcp/127.0.0.1:1", "--name", "m", "--zenoh-user", "irvs", "--api-key", ""]) == 2
    assert "--zenoh-user needs a password" in capsys.readouterr().err
