"""Clients that name a model and a version (`HttpPolicy`, `ZenohPolicy`, `irvs-sim --model NAME[:VERSION]`)
against a real service with a model repository on loopback."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from clients.errors import ServiceError
from clients.http import HttpPolicy
from clients.policy import parse_target
from clients.sim_cli import main as sim_main
from clients.zenoh_policy import ZenohPolicy
from service.protocol.repository import publish_version
from service.settings import ServiceSettings
from tests.service.conftest import LiveServer, free_port

OBS = [[0.1, 0.2]]


@pytest.fixture(scope="module")
def repository(tiny_models, tmp_path_factory):
    """Two models: room (versions 1 and 2, both served) and arm (a flat file); HTTP and Zenoh on loopback."""
    root = tmp_path_factory.mktemp("repo")
    for _ in range(2):
        publish_version(root, "room", lambda path: shutil.copyfile(tiny_models["irvs"], path))
    shutil.copyfile(tiny_models["bc"], root / "arm.onnx")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = ServiceSettings(
        model_repository=root,
        port=free_port(),
        threads=1,
        version_policy="all",
        zenoh_listen=[endpoint],
    )
    server = LiveServer(settings).start()
    try:
        yield server, endpoint
    finally:
        server.stop()


def test_targets_parse():
    assert parse_target("room") == ("room", None) and parse_target("room:12") == ("room", 12)
    for bad in ("room:", "room:0", "room:x", "a b", ":1"):
        with pytest.raises(ValueError):
            parse_target(bad)


def test_http_policy_names_a_model_and_version(repository):
    server, _ = repository
    with (
        HttpPolicy(server.url, model="room", version=1) as pinned,
        HttpPolicy(server.url, model="room") as newest,
    ):
        pinned.wait_ready(60)
        assert (pinned.infer(OBS).version, newest.infer(OBS).version) == (1, 2)
        assert pinned.card()["algorithm"] == "irvs"
    with HttpPolicy(server.url, model="arm") as arm:
        result = arm.infer(OBS)
        assert (result.model, result.version, result.energies) == ("arm", 1, None)
        assert arm.card()["algorithm"] == "bc"
    with HttpPolicy(server.url) as anyone, pytest.raises(ServiceError, match="name one with 'model'"):
        anyone.infer(OBS)
    with HttpPolicy(server.url, model="room", version=7) as missing:
        assert not missing.ready()
        with pytest.raises(ServiceError, match="version 7 of model 'room' is not ready"):
            missing.infer(OBS)


def test_zenoh_policy_names_a_version(repository):
    _, endpoint = repository
    with ZenohPolicy("room", connect=endpoint, mode="stream", version=1, deadline=120) as old:
        assert old.infer(OBS).version == 1
        assert old.card(wait=120)["algorithm"] == "irvs"
    with ZenohPolicy("room", connect=endpoint, deadline=120) as newest:
        assert newest.infer(OBS).version == 2


def test_irvs_sim_takes_a_model_and_version(repository, tmp_path: Path):
    server, endpoint = repository
    for where in (["--server", server.url], ["--zenoh", endpoint]):
        out = tmp_path / f"{where[0][2:]}.json"
        code = sim_main([*where, "--model", "room:1", "--episodes", "1", "--quiet", "--out", str(out)])
        assert code == 0
        assert json.loads(out.read_text())["model"] == "room"
