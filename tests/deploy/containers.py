"""What the container tests share: the tools (a missing one fails the test, never skips it: `.ci/run` installs
them with `scripts/image --install-tools`), the podman flags this kind of host needs, free loopback ports,
waiting for a URL, and the figures the tests measured (printed at the end of the run)."""

from __future__ import annotations

import json
import resource
import shutil
import socket
import subprocess
import time
from pathlib import Path
from typing import Any

import httpx

from tests.deploy.dockerfile import ROOT

# The variable that turns the container tests on (.ci/run's container step sets it).
ENABLE = "IRVS_CONTAINER_TESTS"
SCRIPT = ROOT / "scripts" / "image"
MODEL = ROOT / "models" / "kitchen.onnx"
VERSION = "0.1.0"
SERVICE_IMAGE = f"irvs-service:{VERSION}"
# Hang guards, not speed bars: a loaded 2-core machine builds and starts slowly.
BUILD_TIMEOUT_S = 2400
START_TIMEOUT_S = 300
# The bar for the service image on the Debian bookworm base scripts/image makes.
MAX_IMAGE_BYTES = 500_000_000
# Figures measured by the tests, printed in the run's summary (tests/deploy/conftest.py).
MEASURED: dict[str, Any] = {}


def require(tool: str) -> str:
    path = shutil.which(tool)
    assert path, f"{tool} is missing: install it with scripts/image --install-tools (Debian's packages)"
    return path


def run(
    command: list[str], timeout: float = 600, check: bool = True, **kwargs: Any
) -> subprocess.CompletedProcess:
    done = subprocess.run(command, capture_output=True, text=True, timeout=timeout, **kwargs)
    if check:
        assert done.returncode == 0, (
            f"{' '.join(command)} exited {done.returncode}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
        )
    return done


def ulimits() -> list[str]:
    """--ulimit flags within this host's hard limits: podman's defaults (nofile 1048576) exceed them here, and
    runc then refuses to start the container."""
    nofile = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
    nproc = resource.getrlimit(resource.RLIMIT_NPROC)[1]
    nofile = 65536 if nofile == resource.RLIM_INFINITY else min(nofile, 65536)
    nproc = 4096 if nproc == resource.RLIM_INFINITY else min(nproc, 4096)
    return ["--ulimit", f"nofile={nofile}:{nofile}", "--ulimit", f"nproc={nproc}:{nproc}"]


def podman_run() -> list[str]:
    """`podman run` with runc (crun 1.8 refuses this kind of host's hybrid cgroups) and the limits above."""
    return [require("podman"), "run", "--runtime", require("runc"), *ulimits()]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_ready(url: str, alive: Any, logs: Any, timeout: float = START_TIMEOUT_S) -> float:
    """Seconds until GET url answers 200; `alive()` says whether the container still runs, `logs()` what it said."""
    start = time.monotonic()
    with httpx.Client(timeout=2.0, trust_env=False) as client:
        while time.monotonic() - start < timeout:
            assert alive(), f"the container stopped before {url} answered:\n{logs()}"
            try:
                if client.get(url).status_code == 200:
                    return time.monotonic() - start
            except httpx.TransportError:
                pass
            time.sleep(0.5)
    raise AssertionError(f"{url} did not answer 200 within {timeout} s:\n{logs()}")


def models_folder(tmp_path: Path) -> Path:
    """A folder holding kitchen.onnx that the container's user (uid 10001) can read."""
    folder = tmp_path / "models"
    folder.mkdir()
    shutil.copy(MODEL, folder / "kitchen.onnx")
    folder.chmod(0o755)
    (folder / "kitchen.onnx").chmod(0o644)
    return folder


def build(tmp_path: Path, *args: str, env: dict[str, str] | None = None) -> dict[str, dict[str, Any]]:
    """scripts/image with `args`; what it built, by image name."""
    report = tmp_path / "built.json"
    run([str(SCRIPT), *args, "--json", str(report)], timeout=BUILD_TIMEOUT_S, env=env, cwd=ROOT)
    return {record["name"]: record for record in json.loads(report.read_text())}


def sim_report(path: Path) -> dict[str, Any]:
    report = json.loads(path.read_text())
    assert report["episodes"] == len(report["results"]) >= 1
    assert all(r["steps"] >= 1 for r in report["results"])
    return report
