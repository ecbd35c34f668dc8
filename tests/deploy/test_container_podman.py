"""The irvs-service image built by scripts/image with podman (no registry, no index inside the build) and run as
an operator would: the non-root user on a read-only root filesystem whose one writable path is a /tmp tmpfs, the
model from a read-only /models mount, every capability dropped, the Zenoh login on (an API key), ports published
on loopback only. /readyz and the image's HEALTHCHECK pass, the start is quiet, irvs-sim from this checkout runs
episodes over HTTP and over Zenoh, torch and MuJoCo are absent, and SIGTERM drains and exits 0.

The tests share one container and run in file order; the last one stops it."""

from __future__ import annotations

import json
import re
import secrets
import subprocess
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.deploy.containers import (
    MAX_IMAGE_BYTES,
    MEASURED,
    SERVICE_IMAGE,
    free_port,
    models_folder,
    podman_run,
    require,
    run,
    sim_report,
    wait_ready,
)
from tests.deploy.dockerfile import ROOT

pytestmark = [pytest.mark.container, pytest.mark.timeout(3600)]

EPISODES = 2
# podman stop's grace period: above the service's 30 s drain deadline (docs/deploy.md, "Stopping").
GRACE_S = 40


@dataclass
class Served:
    name: str
    url: str
    zenoh: str
    key: str

    def logs(self) -> str:
        done = run([require("podman"), "logs", self.name], check=False)
        return done.stdout + done.stderr

    def state(self, field: str) -> str:
        return run(
            [require("podman"), "inspect", "--format", "{{.State." + field + "}}", self.name]
        ).stdout.strip()


@pytest.fixture(scope="module")
def served(podman_images: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    models = models_folder(tmp_path_factory.mktemp("served"))
    http, zport = free_port(), free_port()
    served = Served(
        f"irvs-test-{http}", f"http://127.0.0.1:{http}", f"tcp/127.0.0.1:{zport}", secrets.token_hex(16)
    )
    run(
        [
            *podman_run(),
            "--detach",
            "--name",
            served.name,
            "--read-only",
            "--read-only-tmpfs=false",  # podman's extra tmpfs mounts off: /tmp below is the only writable path
            "--tmpfs",
            "/tmp:rw,nosuid,nodev,size=64m,mode=1777",
            "--cap-drop",
            "ALL",
            "--security-opt",
            "no-new-privileges",
            "--volume",
            f"{models}:/models:ro",
            "--publish",
            f"127.0.0.1:{http}:8000",
            "--publish",
            f"127.0.0.1:{zport}:7447",
            "--env",
            f"IRVS_API_KEY={served.key}",
            SERVICE_IMAGE,
            "--model",
            "kitchen.onnx",
        ]
    )
    try:
        MEASURED["podman ready_s"] = round(
            wait_ready(f"{served.url}/readyz", lambda: served.state("Running") == "true", served.logs), 1
        )
        yield served
    finally:
        run([require("podman"), "rm", "--force", "--time", "0", served.name], check=False)


def test_the_image_is_small_and_says_how_it_runs(podman_images: dict[str, Any]) -> None:
    record = podman_images["service"]
    assert record["base"] == "irvs-base:bookworm" and record["bytes"] <= MAX_IMAGE_BYTES, record
    (image,) = json.loads(run([require("podman"), "image", "inspect", SERVICE_IMAGE]).stdout)
    assert image["Config"]["User"] == "10001:10001" and image["Config"]["Entrypoint"] == ["irvs-service"]
    # Built in Docker format: an OCI image would have lost the HEALTHCHECK.
    assert "/healthz" in " ".join(image["Healthcheck"]["Test"])


def test_runs_as_the_non_root_user_on_a_read_only_root(served: Served) -> None:
    podman = require("podman")
    assert run([podman, "exec", served.name, "id", "-u"]).stdout.strip() == "10001"
    assert served.state("Running") == "true"
    refused = run([podman, "exec", served.name, "touch", "/opt/venv/probe"], check=False)
    assert refused.returncode != 0 and "Read-only file system" in refused.stderr
    run([podman, "exec", served.name, "touch", "/tmp/probe"])  # the declared writable path
    # The model folder is the operator's, read-only.
    assert run([podman, "exec", served.name, "touch", "/models/probe"], check=False).returncode != 0


def test_readyz_and_the_image_healthcheck_pass(served: Served) -> None:
    with httpx.Client(timeout=30, trust_env=False) as client:
        ready = client.get(f"{served.url}/readyz")
        assert ready.status_code == 200 and ready.json()["model"] == "kitchen"
        # The key is on: /act without it is refused, with it served.
        assert client.post(f"{served.url}/act", json={"observations": [[0.0] * 81]}).status_code == 401
    done = run([require("podman"), "healthcheck", "run", served.name], check=False)
    assert done.returncode == 0, done.stdout + done.stderr


def test_the_start_is_quiet(served: Served) -> None:
    """No third-party warning in the log at the default level (ONNX Runtime's telemetry warning was the first
    line, in ANSI colour), nothing at WARNING or above."""
    lines = [line for line in served.logs().splitlines() if line.strip()]
    assert lines, "the service logged nothing"
    loud = [
        line
        for line in lines
        if "\x1b[" in line or re.search(r"\b(WARNING|ERROR|CRITICAL)\b|\[W:|\[E:|Traceback", line)
    ]
    assert not loud, "\n".join(loud)
    assert any("loaded irvs model kitchen.onnx" in line for line in lines)


def _sim(tmp_path: Path, name: str, *args: str) -> subprocess.CompletedProcess:
    out = tmp_path / f"{name}.json"
    command = [sys.executable, "-m", "clients.sim_cli", *args, "--episodes", str(EPISODES), "--out", str(out)]
    return run([*command, "--quiet"], check=False, timeout=1800, cwd=ROOT)


def test_irvs_sim_over_http(served: Served, tmp_path: Path) -> None:
    done = _sim(tmp_path, "http", "--server", served.url, "--api-key", served.key, "--wait", "60")
    assert done.returncode == 0, done.stdout + done.stderr
    report = sim_report(tmp_path / "http.json")
    assert report["transport"] == "http" and report["episodes"] == EPISODES
    MEASURED["podman sim http"] = _figures(report)


def test_irvs_sim_over_zenoh_logs_in(served: Served, tmp_path: Path) -> None:
    zenoh = ["--zenoh", served.zenoh, "--model", "kitchen"]
    # The image's Zenoh login is on: without credentials the sim finds no service.
    refused = _sim(tmp_path, "anonymous", *zenoh, "--wait", "5")
    assert refused.returncode == 1, refused.stdout + refused.stderr
    done = _sim(tmp_path, "zenoh", *zenoh, "--zenoh-user", "irvs", "--api-key", served.key, "--wait", "60")
    assert done.returncode == 0, done.stdout + done.stderr
    report = sim_report(tmp_path / "zenoh.json")
    assert report["transport"] == "zenoh-stream" and report["episodes"] == EPISODES
    MEASURED["podman sim zenoh"] = _figures(report)


def _figures(report: dict[str, Any]) -> dict[str, Any]:
    return {
        "episodes": report["episodes"],
        "steps": sum(r["steps"] for r in report["results"]),
        "mean_return": report["mean_return"],
        "p50_ms": round(report["latency_p50_ms"], 1),
        "p99_ms": round(report["latency_p99_ms"], 1),
    }


def test_pip_list_holds_neither_torch_nor_mujoco(served: Served) -> None:
    listed = run(
        [require("podman"), "exec", served.name, "pip", "list", "--format", "json", "--no-cache-dir"]
    )
    names = {package["name"].lower().replace("_", "-") for package in json.loads(listed.stdout)}
    assert {"irvs", "onnxruntime", "eclipse-zenoh", "fastapi"} <= names
    assert not names & {"torch", "mujoco", "gymnasium", "gymnasium-robotics", "minari"}, sorted(names)


def test_sigterm_drains_and_exits_0(served: Served) -> None:
    """Requests in flight when `podman stop` sends SIGTERM are answered; the process exits 0 well within the
    grace period (a kill at its end would read 137)."""
    body = {"observations": [[0.0] * 81], "steps": 100, "num_samples": 256}
    headers = {"Authorization": f"Bearer {served.key}"}
    with httpx.Client(timeout=120, trust_env=False, headers=headers) as client, ThreadPoolExecutor(8) as pool:
        futures = [pool.submit(client.post, f"{served.url}/act", json={**body, "seed": i}) for i in range(8)]
        time.sleep(0.3)  # sent, and being served
        start = time.monotonic()
        stopped = run(
            [require("podman"), "stop", "--time", str(GRACE_S), served.name], check=False, timeout=120
        )
        elapsed = time.monotonic() - start
        answers = [future.result() for future in futures]
    assert stopped.returncode == 0, stopped.stderr
    assert served.state("ExitCode") == "0", served.logs()[-3000:]
    assert elapsed < GRACE_S
    assert all(a.status_code in (200, 503) for a in answers), [a.text for a in answers]
    assert any(a.status_code == 200 for a in answers)
    assert "every accepted request was served" in served.logs()
    MEASURED["podman stop"] = {
        "exit_code": 0,
        "seconds": round(elapsed, 1),
        "answered_200": sum(a.status_code == 200 for a in answers),
    }
