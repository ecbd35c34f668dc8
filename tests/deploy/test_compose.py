"""deploy/compose.yaml, parsed and resolved as Docker Compose does (variables from their defaults, relative paths
against the file's folder) and checked for its topology, and the router config it mounts, opened as a real Zenoh
router on loopback."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh

from tests.deploy.dockerfile import ROOT, stages

COMPOSE = ROOT / "deploy" / "compose.yaml"
ROUTER_CONFIG = ROOT / "deploy" / "zenoh" / "router.json5"
# The Compose-spec service keys this file may use; anything else is a typo (Compose itself refuses unknown keys).
SERVICE_KEYS = {
    "build", "command", "depends_on", "env_file", "environment", "healthcheck", "image", "init", "ports",
    "read_only", "restart", "stop_grace_period", "tmpfs", "volumes",
}  # fmt: skip
VARIABLE = re.compile(r"\$\{(\w+)(?::-([^}]*))?\}")


def resolve(path: Path) -> dict[str, Any]:
    """The compose file with ${VAR:-default} replaced by its default and bind-mount sources made absolute."""

    def interpolate(value: Any) -> Any:
        if isinstance(value, str):

            def default(match: re.Match[str]) -> str:
                if match.group(2) is None:
                    raise AssertionError(f"{match.group(0)} in {path.name} has no default")
                return match.group(2)

            return VARIABLE.sub(default, value)
        if isinstance(value, list):
            return [interpolate(v) for v in value]
        if isinstance(value, dict):
            return {k: interpolate(v) for k, v in value.items()}
        return value

    resolved = interpolate(yaml.safe_load(path.read_text()))
    assert set(resolved) <= {"name", "services", "volumes", "networks"}, (
        f"unknown top-level keys in {path.name}"
    )
    for name, service in resolved["services"].items():
        unknown = set(service) - SERVICE_KEYS
        assert not unknown, f"service {name} has keys Compose does not know: {sorted(unknown)}"
        mounts = []
        for volume in service.get("volumes", []):
            source, target, *mode = volume.split(":")
            if source.startswith("."):
                source = str((path.parent / source).resolve())
            mounts.append({"source": source, "target": target, "read_only": mode == ["ro"]})
        service["volumes"] = mounts
        if "build" in service:
            service["build"]["context"] = str((path.parent / service["build"]["context"]).resolve())
        service["ports"] = [int(p.split(":")[-1]) for p in service.get("ports", [])]
    return resolved


@pytest.fixture(scope="module")
def resolved() -> dict[str, Any]:
    return resolve(COMPOSE)


def _pin(name: str) -> str:
    for line in (ROOT / "deploy" / "requirements-service.txt").read_text().splitlines():
        if line.startswith(f"{name}=="):
            return line.split("==", 1)[1]
    raise AssertionError(f"{name} is not pinned")


def test_three_services_router_service_sim(resolved: dict[str, Any]) -> None:
    assert set(resolved["services"]) == {"router", "service", "sim"}


def test_router_runs_the_zenoh_image_with_the_repository_config(resolved: dict[str, Any]) -> None:
    router = resolved["services"]["router"]
    image, tag = router["image"].split(":")
    assert image == "eclipse/zenoh"  # ZENOH_ROUTER_IMAGE=irvs-zenoh-router where it cannot be pulled
    assert tag == _pin("eclipse-zenoh"), "the router's release should match the service's eclipse-zenoh"
    (volume,) = router["volumes"]
    assert Path(volume["source"]) == ROUTER_CONFIG and volume["read_only"]
    assert router["command"] == ["-c", volume["target"]]
    assert router["ports"] == [7447]


def test_service_is_the_image_connected_through_the_router(resolved: dict[str, Any]) -> None:
    service = resolved["services"]["service"]
    assert Path(service["build"]["context"]) == ROOT and service["build"]["dockerfile"] == "Dockerfile"
    command = service["command"]
    assert command == ["--model-repository", "/models", "--model-control-mode", "poll"]
    # The model folder is mounted read-only where the repository is read (the image's WORKDIR).
    (workdir,) = stages()[-1].all("WORKDIR")
    (models,) = service["volumes"]
    assert models["target"] == command[1] == workdir.args and models["read_only"]
    assert service["environment"]["IRVS_ZENOH_CONNECT"] == "tcp/router:7447"
    assert service["read_only"] is True
    assert "/readyz" in " ".join(service["healthcheck"]["test"])
    assert "127.0.0.1:8001/readyz" in " ".join(service["healthcheck"]["test"])  # the probes' own port
    # The API key comes from the shell that runs compose, unset when it is unset there (a null value: Docker
    # Compose and podman-compose 1.0.3 both pass it through; the latter rejects env_file's mapping form).
    assert "IRVS_API_KEY" in service["environment"] and service["environment"]["IRVS_API_KEY"] is None
    assert "env_file" not in service and service["tmpfs"] == ["/tmp"]
    assert service["ports"] == [8000]


def test_sim_client_runs_irvs_sim_over_zenoh_once_the_service_is_ready(resolved: dict[str, Any]) -> None:
    sim = resolved["services"]["sim"]
    dockerfile = ROOT / sim["build"]["dockerfile"]
    assert dockerfile.is_file()
    (entrypoint,) = stages(dockerfile)[-1].all("ENTRYPOINT")
    assert entrypoint.exec_form() == ["irvs-sim"]
    command = sim["command"]
    assert command[command.index("--zenoh") + 1] == "tcp/router:7447"
    # The sim asks for a model of the repository by name (kitchen.onnx, or kitchen/VERSION/model.onnx).
    assert command[command.index("--model") + 1] == "kitchen"
    # Everything goes through the router, the model card included (the service's irvs/<name>/model queryable).
    assert "--card" not in command and "--server" not in command
    assert sim["depends_on"]["service"]["condition"] == "service_healthy"
    # podman-compose 1.0.3 ignores that condition: the sim's own wait for the card covers a slow start.
    assert float(command[command.index("--wait") + 1]) >= 120
    # irvs-sim's own parser accepts the command.
    from clients.sim_cli import build_parser

    args = build_parser().parse_args(command)
    assert args.zenoh == "tcp/router:7447" and args.episodes >= 1


def test_a_misspelt_key_is_caught(tmp_path: Path) -> None:
    broken = yaml.safe_load(COMPOSE.read_text())
    broken["services"]["service"]["helthcheck"] = broken["services"]["service"].pop("healthcheck")
    path = tmp_path / "compose.yaml"
    path.write_text(yaml.safe_dump(broken))
    with pytest.raises(AssertionError, match="helthcheck"):
        resolve(path)


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_router_config_routes_a_query_between_two_peers() -> None:
    """The compose/k8s router config opens as a Zenoh router; two peers that know only its endpoint find each
    other through it (the service and a sim, in miniature)."""
    config = zenoh.Config.from_file(str(ROUTER_CONFIG))
    assert json.loads(config.get_json("mode")) == "router"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/[::]:7447"]
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    config.insert_json5(
        "listen/endpoints", json.dumps([endpoint])
    )  # loopback here instead of every interface

    def peer() -> zenoh.Session:
        from service.protocol.zenoh_config import zenoh_config

        return zenoh.open(zenoh_config(connect=[endpoint], listen=["tcp/127.0.0.1:0"]))

    with zenoh.open(config) as router, peer() as served, peer() as asking:
        queryable = served.declare_queryable(
            "irvs/probe/act", lambda query: query.reply(query.key_expr, b"ok")
        )
        # A hang guard, not a speed bar: on a loaded machine the peers may take a while to meet through the router.
        deadline = time.monotonic() + 180
        replies: list[bytes] = []
        while not replies and time.monotonic() < deadline:
            replies = [r.ok.payload.to_bytes() for r in asking.get("irvs/probe/act", timeout=60.0) if r.ok]
            if not replies:
                time.sleep(0.1)  # no route to the queryable yet
        queryable.undeclare()
        assert replies == [b"ok"]
        assert len(list(router.info.peers_zid())) == 2


def test_the_router_image_script_routes_a_query_and_stops_on_sigterm() -> None:
    """deploy/zenoh/router.py (the irvs-zenoh-router image's entrypoint, with compose's `-c FILE`) on loopback:
    two peers that know only its endpoint find each other through it; SIGTERM stops it with exit 0."""
    import signal
    import subprocess
    import sys

    from tests.deploy.dockerfile import stages as dockerfile_stages

    router_dockerfile = ROOT / "deploy" / "router.Dockerfile"
    final = dockerfile_stages(router_dockerfile)[-1]
    (entrypoint,) = final.all("ENTRYPOINT")
    (cmd,) = final.all("CMD")
    assert entrypoint.exec_form() == ["python", "/opt/router/router.py"]
    assert cmd.exec_form() == resolve(COMPOSE)["services"]["router"]["command"]
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    script = ROOT / "deploy" / "zenoh" / "router.py"
    router = subprocess.Popen(
        [sys.executable, str(script), "-c", str(ROUTER_CONFIG), "--listen", endpoint],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        from service.protocol.zenoh_config import zenoh_config

        def peer() -> zenoh.Session:
            return zenoh.open(zenoh_config(connect=[endpoint], listen=["tcp/127.0.0.1:0"]))

        with peer() as served, peer() as asking:
            queryable = served.declare_queryable("irvs/probe/act", lambda q: q.reply(q.key_expr, b"ok"))
            deadline = time.monotonic() + 180  # a hang guard on a loaded machine
            replies: list[bytes] = []
            while not replies and time.monotonic() < deadline and router.poll() is None:
                replies = [
                    r.ok.payload.to_bytes() for r in asking.get("irvs/probe/act", timeout=10.0) if r.ok
                ]
                if not replies:
                    time.sleep(0.2)
            queryable.undeclare()
        assert replies == [b"ok"]
        router.send_signal(signal.SIGTERM)
        out, _ = router.communicate(timeout=60)
        assert router.returncode == 0, out
        assert "listening on ['" + endpoint + "']" in out
    finally:
        if router.poll() is None:
            router.kill()
            router.wait()
    # A config that is not a router's is refused in one line.
    done = subprocess.run(
        [sys.executable, str(script), "-c", str(ROUTER_CONFIG.with_name("missing.json5"))],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2 and done.stderr.startswith("zenoh-router: error: cannot read")
