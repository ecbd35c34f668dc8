"""The same Dockerfile built by Debian's docker.io (Docker 20.10) with its legacy builder, as scripts/image does
with --engine docker: a dockerd of the test's own (its own data root and socket, --iptables=false --bridge=none,
stopped afterwards), the Debian base imported from scripts/image's cache, the wheelhouse, no network inside the
build. The image it makes then serves the model until Docker's own health check says healthy, and stops with
exit 0 on SIGTERM."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.deploy.containers import (
    MAX_IMAGE_BYTES,
    MEASURED,
    SERVICE_IMAGE,
    START_TIMEOUT_S,
    build,
    free_port,
    models_folder,
    require,
    run,
    ulimits,
    wait_ready,
)

pytestmark = [pytest.mark.container, pytest.mark.timeout(3600)]


@pytest.fixture(scope="module")
def docker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """The environment that points Debian's docker client at a dockerd started here."""
    dockerd = require("dockerd")
    # Debian's client from the daemon's package (/usr/sbin/dockerd, /usr/bin/docker), before any other docker on
    # PATH (a newer client's legacy builder warns that it is deprecated).
    packaged = Path(dockerd).parent.parent / "bin" / "docker"
    client = str(packaged) if packaged.is_file() else require("docker")
    root = Path(tmp_path_factory.mktemp("dockerd"))
    socket = root / "docker.sock"
    log = (root / "dockerd.log").open("w")
    daemon = subprocess.Popen(
        [
            dockerd,
            "--iptables=false",
            "--bridge=none",
            "--data-root", str(root / "data"),
            "--exec-root", str(root / "exec"),
            "--pidfile", str(root / "dockerd.pid"),
            "--host", f"unix://{socket}",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )  # fmt: skip
    env = {**os.environ, "DOCKER_HOST": f"unix://{socket}", "DOCKER": client, "DOCKER_BUILDKIT": "0"}
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while run([client, "version"], check=False, env=env).returncode != 0:
            assert daemon.poll() is None, (
                f"dockerd exited {daemon.returncode}:\n{(root / 'dockerd.log').read_text()}"
            )
            assert time.monotonic() < deadline, (root / "dockerd.log").read_text()[-3000:]
            time.sleep(1)
        yield env
    finally:
        daemon.send_signal(signal.SIGTERM)
        try:
            daemon.wait(timeout=120)
        except subprocess.TimeoutExpired:
            daemon.kill()
            daemon.wait()
        log.close()
        # dockerd leaves its netns folder mounted under the exec root.
        mounts = [line.split()[1] for line in Path("/proc/self/mounts").read_text().splitlines()]
        for mount in sorted((m for m in mounts if m.startswith(f"{root}/")), reverse=True):
            run(["umount", "--lazy", mount], check=False)
        shutil.rmtree(root, ignore_errors=True)


def test_the_legacy_builder_builds_the_dockerfile_and_the_image_serves(
    docker: dict[str, str], tmp_path: Path
) -> None:
    client = docker["DOCKER"]
    built = build(tmp_path, "--engine", "docker", "--images", "service", env=docker)["service"]
    MEASURED["docker legacy builder service image"] = {
        "build_s": round(float(built["seconds"]), 1),
        "mb": round(built["bytes"] / 1e6, 1),
    }
    assert built["bytes"] <= MAX_IMAGE_BYTES, built
    config = json.loads(run([client, "image", "inspect", SERVICE_IMAGE], env=docker).stdout)[0]["Config"]
    assert config["User"] == "10001:10001" and config["Entrypoint"] == ["irvs-service"]
    assert "/healthz" in " ".join(config["Healthcheck"]["Test"])

    # --bridge=none leaves host networking: the service on a loopback port, as an operator would there.
    port = free_port()
    name = f"irvs-docker-test-{port}"
    run(
        [
            client, "run", "--detach", "--name", name, "--network", "host", *ulimits(),
            "--read-only", "--tmpfs", "/tmp:rw,nosuid,nodev,size=64m", "--cap-drop", "ALL",
            "--volume", f"{models_folder(tmp_path)}:/models:ro",
            "--env", "IRVS_HOST=127.0.0.1", "--env", f"IRVS_PORT={port}",
            "--env", f"IRVS_ZENOH_LISTEN=tcp/127.0.0.1:{free_port()}",
            SERVICE_IMAGE, "--model", "kitchen.onnx",
        ],
        env=docker,
    )  # fmt: skip

    def state(field: str) -> str:
        return run(
            [client, "inspect", "--format", "{{json .State." + field + "}}", name], env=docker
        ).stdout.strip()

    def logs() -> str:
        done = run([client, "logs", name], check=False, env=docker)
        return done.stdout + done.stderr

    try:
        wait_ready(f"http://127.0.0.1:{port}/readyz", lambda: state("Running") == "true", logs)
        # Docker runs the image's HEALTHCHECK itself (every 15 s): healthy once one has passed.
        deadline = time.monotonic() + START_TIMEOUT_S
        while (health := json.loads(state("Health"))["Status"]) != "healthy":
            assert health in ("starting", "healthy") and time.monotonic() < deadline, (health, logs())
            time.sleep(1)
        run([client, "stop", "--time", "40", name], env=docker, timeout=120)
        assert state("ExitCode") == "0", logs()
        MEASURED["docker stop exit code"] = 0
    finally:
        run([client, "rm", "--force", name], check=False, env=docker)
