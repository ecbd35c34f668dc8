"""deploy/compose.yaml, resolved by the real Docker Compose (v2, from the compose-go package; no engine needed),
and the router config it mounts, opened as a real Zenoh router on loopback."""

from __future__ import annotations

import json
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh

from tests.deploy.dockerfile import ROOT, stages

COMPOSE = ROOT / "deploy" / "compose.yaml"
ROUTER_CONFIG = ROOT / "deploy" / "zenoh" / "router.json5"


def _compose_binary() -> Path:
    if sys.platform != "linux" or platform.machine() != "x86_64":
        pytest.skip("the compose-go package ships Docker Compose for linux x86_64 only")
    import compose  # the compose-go package: Docker Compose v2 as a package file

    binary = Path(compose.__file__).parent / "docker-compose"
    assert binary.is_file(), (
        "compose-go is installed without its docker-compose binary; reinstall the dev extra"
    )
    return binary


@pytest.fixture(scope="module")
def resolved() -> dict[str, Any]:
    """The compose file as Docker Compose itself reads it: schema-checked, variables interpolated, paths absolute."""
    done = subprocess.run(
        [str(_compose_binary()), "-f", str(COMPOSE), "config", "--format", "json"],
        capture_output=True,
        text=True,
        env={"PATH": "/usr/bin:/bin"},  # no IRVS_* of the caller's: the defaults are what is checked
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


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
    assert image == "eclipse/zenoh"
    assert tag == _pin("eclipse-zenoh"), "the router's release should match the service's eclipse-zenoh"
    (volume,) = router["volumes"]
    assert Path(volume["source"]) == ROUTER_CONFIG and volume["read_only"]
    assert router["command"] == ["-c", volume["target"]]
    assert [p["target"] for p in router["ports"]] == [7447]


def test_service_is_the_image_connected_through_the_router(resolved: dict[str, Any]) -> None:
    service = resolved["services"]["service"]
    assert Path(service["build"]["context"]) == ROOT and service["build"]["dockerfile"] == "Dockerfile"
    assert service["command"] == ["--model", "kitchen.onnx"]
    # The model folder is mounted where the image's WORKDIR resolves --model.
    (workdir,) = stages()[-1].all("WORKDIR")
    (models,) = service["volumes"]
    assert models["target"] == workdir.args and models["read_only"]
    assert service["environment"]["IRVS_ZENOH_CONNECT"] == "tcp/router:7447"
    assert service["read_only"] is True
    assert "/readyz" in " ".join(service["healthcheck"]["test"])
    assert [p["target"] for p in service["ports"]] == [8000]


def test_sim_client_runs_irvs_sim_over_zenoh_once_the_service_is_ready(resolved: dict[str, Any]) -> None:
    sim = resolved["services"]["sim"]
    dockerfile = ROOT / sim["build"]["dockerfile"]
    assert dockerfile.is_file()
    (entrypoint,) = stages(dockerfile)[-1].all("ENTRYPOINT")
    assert entrypoint.exec_form() == ["irvs-sim"]
    command = sim["command"]
    assert command[command.index("--zenoh") + 1] == "tcp/router:7447"
    # The name the sim asks for is the stem of the model file the service serves.
    assert command[command.index("--name") + 1] + ".onnx" == resolved["services"]["service"]["command"][1]
    service_port = resolved["services"]["service"]["ports"][0]["target"]
    assert command[command.index("--card") + 1] == f"http://service:{service_port}/v1/model"
    assert sim["depends_on"]["service"]["condition"] == "service_healthy"
    # irvs-sim's own parser accepts the command.
    from clients.sim_cli import build_parser

    args = build_parser().parse_args(command)
    assert args.zenoh == "tcp/router:7447" and args.episodes >= 1


def test_compose_refuses_a_broken_file(tmp_path: Path) -> None:
    # The check above can fail: the same binary rejects a service key that the compose schema does not know.
    broken = yaml.safe_load(COMPOSE.read_text())
    broken["services"]["service"]["helthcheck"] = broken["services"]["service"].pop("healthcheck")
    path = tmp_path / "compose.yaml"
    path.write_text(yaml.safe_dump(broken))
    done = subprocess.run(
        [str(_compose_binary()), "-f", str(path), "config", "--quiet"], capture_output=True, text=True
    )
    assert done.returncode != 0 and "helthcheck" in done.stderr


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
        from clients.zenoh_policy import zenoh_config

        return zenoh.open(zenoh_config(connect=[endpoint], listen=["tcp/127.0.0.1:0"]))

    with zenoh.open(config) as router, peer() as served, peer() as asking:
        queryable = served.declare_queryable(
            "irvs/probe/act", lambda query: query.reply(query.key_expr, b"ok")
        )
        deadline = time.monotonic() + 10
        replies: list[bytes] = []
        while not replies and time.monotonic() < deadline:
            replies = [r.ok.payload.to_bytes() for r in asking.get("irvs/probe/act", timeout=1.0) if r.ok]
        queryable.undeclare()
        assert replies == [b"ok"]
        assert len(list(router.info.peers_zid())) == 2
