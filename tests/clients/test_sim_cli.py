"""`irvs-sim` end to end: didactic episodes over HTTP and over Zenoh against a real service, same seeds, same
episodes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from clients.sim_cli import main
from tests.clients.conftest import RunningService, free_port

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
    assert "--zenoh needs --name" in capsys.readouterr().err
    assert main(["--server", service.url, "--env", "PointMaze_UMaze-v3", "--episodes", "1", "--quiet"]) == 2
    assert "records no obs_keys" in capsys.readouterr().err
    assert main(["--server", f"http://127.0.0.1:{free_port()}", "--quiet"]) == 1
    assert "is irvs-service running there?" in capsys.readouterr().err
    assert main(["--server", service.url, "--env", "Pendulum-v1", "--episodes", "1", "--quiet"]) == 2
    assert "expects obs_dim 2" in capsys.readouterr().err
