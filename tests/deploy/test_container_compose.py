"""deploy/compose.yaml brought up for real by Debian's podman-compose (1.0.3) on the images scripts/image built:
the router (irvs-zenoh-router, where eclipse/zenoh cannot be pulled), the service with an API key (so its Zenoh
login is on), and the sim, which finishes its episodes over Zenoh through the router and writes its report to
the mounted folder. Ports are published on loopback only."""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.deploy.containers import (
    MEASURED,
    free_port,
    models_folder,
    require,
    run,
    sim_report,
    ulimits,
    wait_ready,
)
from tests.deploy.dockerfile import ROOT

pytestmark = [pytest.mark.container, pytest.mark.timeout(3600)]

COMPOSE = ROOT / "deploy" / "compose.yaml"
EPISODES = 2


def test_compose_up_router_service_and_sim(podman_images: dict[str, Any], tmp_path: Path) -> None:
    podman, compose = require("podman"), require("podman-compose")
    reports = tmp_path / "reports"
    reports.mkdir()
    reports.chmod(0o777)  # the sim writes as uid 10001
    http = free_port()
    project = f"irvstest{http}"
    router_image, router_tag = podman_images["router"]["image"].split(":")
    env = {
        **os.environ,
        "ZENOH_ROUTER_IMAGE": f"localhost/{router_image}",
        "ZENOH_VERSION": router_tag,
        "IRVS_MODELS": str(models_folder(tmp_path)),
        "IRVS_REPORTS": str(reports),
        "IRVS_SIM_EPISODES": str(EPISODES),
        "IRVS_PUBLISH": f"127.0.0.1:{http}",
        "ZENOH_PUBLISH": f"127.0.0.1:{free_port()}",
        "IRVS_API_KEY": secrets.token_hex(16),
    }
    # runc and limits within the host's: as for podman run (tests/deploy/containers.py).
    base = [
        compose,
        "-p",
        project,
        "-f",
        str(COMPOSE),
        "--podman-run-args",
        " ".join(["--runtime", "runc", *ulimits()]),
    ]
    names = {service: f"{project}_{service}_1" for service in ("router", "service", "sim")}

    def logs(service: str) -> str:
        done = run([podman, "logs", names[service]], check=False)
        return done.stdout + done.stderr

    def state(service: str, field: str) -> str:
        return run([podman, "inspect", "--format", "{{.State." + field + "}}", names[service]]).stdout.strip()

    try:
        run([*base, "up", "--detach", "--no-build"], env=env, timeout=600)
        wait_ready(
            f"http://127.0.0.1:{http}/readyz",
            lambda: state("service", "Running") == "true",
            lambda: logs("service"),
        )
        # podman-compose exits 0 even when a container failed to start: the router must be up too.
        assert state("router", "Running") == "true", logs("router")
        # compose's own health check on the service (/readyz), run by podman.
        done = run([podman, "healthcheck", "run", names["service"]], check=False)
        assert done.returncode == 0, done.stdout + done.stderr
        # The sim runs its episodes and exits; its exit code is the verdict.
        waited = run([podman, "wait", names["sim"]], timeout=1800)
        assert waited.stdout.strip() == "0", logs("sim")
        report = sim_report(reports / "sim-report.json")
        assert report["episodes"] == EPISODES and report["transport"] == "zenoh-stream", report
        MEASURED["compose sim zenoh via router"] = {
            "episodes": report["episodes"],
            "steps": sum(r["steps"] for r in report["results"]),
            "p50_ms": round(report["latency_p50_ms"], 1),
            "p99_ms": round(report["latency_p99_ms"], 1),
        }
        # The key guards HTTP as it would outside compose.
        with httpx.Client(timeout=30, trust_env=False) as client:
            assert (
                client.post(f"http://127.0.0.1:{http}/act", json={"observations": [[0.0]]}).status_code == 401
            )
        run([podman, "stop", "--time", "40", names["service"]], timeout=120)
        assert state("service", "ExitCode") == "0", logs("service")
        assert "every accepted request was served" in logs("service")
        run([podman, "stop", "--time", "10", names["router"]], timeout=120)
        assert state("router", "ExitCode") == "0", logs("router")
        MEASURED["compose stop exit codes"] = {"service": 0, "router": 0}
    finally:
        run([*base, "down", "--timeout", "5"], env=env, check=False, timeout=600)
        run([podman, "network", "rm", "--force", f"{project}_default"], check=False)
