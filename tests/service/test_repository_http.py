"""The model repository through a real uvicorn on loopback: a version swapped while 64 clients send requests,
stock tritonclient repository calls, a bad file dropped into the folder, several models behind one /act, the
API key on load and unload, and each model on its own Zenoh keys."""

from __future__ import annotations

import asyncio
import json
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import zenoh

from service.protocol.repository import publish_version
from service.settings import ServiceSettings
from tests.prometheus import has_metric
from tests.service.conftest import LIMIT_S, LiveServer, free_port, zenoh_get

tritonhttp = pytest.importorskip("tritonclient.http")
from tritonclient.utils import InferenceServerException  # noqa: E402

OBS = [[0.1, 0.2]]


@contextmanager
def repository_server(root: Path, **overrides: Any) -> Iterator[LiveServer]:
    values: dict[str, Any] = {"no_zenoh": True, "threads": 1, **overrides}
    server = LiveServer(ServiceSettings(model_repository=root, port=free_port(), **values)).start()
    try:
        yield server
    finally:
        server.stop()


def _copy(model: Path):
    return lambda path: shutil.copyfile(model, path)


def _index(client: httpx.Client) -> dict[tuple[str, str], dict[str, str]]:
    rows = client.post("/v2/repository/index").json()
    return {(row["name"], row["version"]): row for row in rows}


def _until(check, what: str) -> None:
    end = time.monotonic() + LIMIT_S
    while not check():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_a_swap_under_64_clients_answers_every_request(tmp_path: Path, tiny_models):
    publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    with repository_server(tmp_path, model_control_mode="poll", repository_poll_s=0.2) as server:
        answers: list[tuple[int, int | None]] = []
        newer = [0]  # answers from version 2 so far
        probes: list[int] = []
        swapped = asyncio.Event()

        async def client_loop(client: httpx.AsyncClient, end: float) -> None:
            # Each client keeps asking until the new version has answered a while (or the hang guard).
            while time.monotonic() < end:
                resp = await client.post("/act", json={"observations": OBS})
                version = resp.json().get("version") if resp.status_code == 200 else None
                answers.append((resp.status_code, version))
                newer[0] += version == 2
                if newer[0] >= 256:
                    return

        async def probe_loop(client: httpx.AsyncClient, end: float) -> None:
            while time.monotonic() < end and newer[0] < 256:
                probes.append((await client.get("/readyz")).status_code)
                await asyncio.sleep(0.05)

        async def run() -> None:
            end = time.monotonic() + LIMIT_S
            limits = httpx.Limits(max_connections=80, max_keepalive_connections=80)
            async with httpx.AsyncClient(base_url=server.url, timeout=LIMIT_S, limits=limits) as client:
                tasks = [asyncio.create_task(client_loop(client, end)) for _ in range(64)]
                probe = asyncio.create_task(probe_loop(client, end))
                while len(answers) < 200:
                    await asyncio.sleep(0.02)
                await asyncio.to_thread(publish_version, tmp_path, "room", _copy(tiny_models["irvs"]))
                swapped.set()
                await asyncio.gather(*tasks, probe)

        asyncio.run(run())
        codes = {code for code, _ in answers}
        assert codes == {200}, f"answers other than 200: {sorted(codes)}"
        versions = [v for _, v in answers]
        assert set(versions) == {1, 2}, set(versions)
        assert versions.index(2) > 0 and versions[-1] == 2
        assert set(probes) == {200}, probes
        with server.client() as client:
            _until(lambda: _index(client)[("room", "1")]["state"] == "UNAVAILABLE", "version 1 to unload")
            index = _index(client)
            assert index[("room", "2")]["state"] == "READY"
            # Retired, then (at the next look at the folder) left out by the policy.
            assert index[("room", "1")]["reason"] in {
                "retired: version 2 serves now",
                "not chosen by the version policy (latest:1)",
            }
        assert server.app.state.repository.dropped == 0


def test_stock_tritonclient_repository_calls(tmp_path: Path, tiny_models):
    for _ in range(2):
        publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    with repository_server(tmp_path, model_control_mode="explicit") as server:
        client = tritonhttp.InferenceServerClient(url=server.url.removeprefix("http://"))
        try:
            assert client.get_model_repository_index() == [
                {"name": "room", "version": "1", "state": "UNAVAILABLE", "reason": "not loaded"},
                {"name": "room", "version": "2", "state": "UNAVAILABLE", "reason": "not loaded"},
            ]
            assert not client.is_model_ready("room")
            client.load_model("room")
            assert client.is_model_ready("room") and client.is_model_ready("room", "2")
            assert not client.is_model_ready("room", "1")
            index = client.get_model_repository_index()
            assert [(r["version"], r["state"]) for r in index] == [("1", "UNAVAILABLE"), ("2", "READY")]
            # Both versions under a load call's config (Triton's JSON form); infer names a version.
            client.load_model("room", config=json.dumps({"version_policy": {"all": {}}}))
            assert client.is_model_ready("room", "1") and client.is_model_ready("room", "2")
            obs = np.asarray(OBS, dtype=np.float32)
            tensor = tritonhttp.InferInput("obs", list(obs.shape), "FP32")
            tensor.set_data_from_numpy(obs)
            for version in ("1", "2"):
                result = client.infer("room", [tensor], model_version=version, parameters={"seed": 1})
                assert result.get_response()["model_version"] == version
                assert result.as_numpy("action").shape == (1, 2)
            assert client.infer("room", [tensor]).get_response()["model_version"] == "2"
            assert client.get_model_metadata("room")["versions"] == ["2", "1"]
            client.unload_model("room")
            assert not client.is_model_ready("room")
            with pytest.raises(InferenceServerException, match="no version ready"):
                client.infer("room", [tensor])
            with pytest.raises(InferenceServerException, match="not in the repository"):
                client.load_model("maze")
        finally:
            client.close()


def test_a_bad_file_is_unavailable_with_its_reason_and_the_rest_keep_serving(tmp_path: Path, tiny_models):
    publish_version(tmp_path, "room", _copy(tiny_models["irvs"]))
    shutil.copyfile(tiny_models["bc"], tmp_path / "arm.onnx")
    with (
        repository_server(tmp_path, model_control_mode="poll", repository_poll_s=0.1) as server,
        server.client() as client,
    ):
        # Half of an export, as a copy cut short leaves it.
        half = tiny_models["irvs"].read_bytes()[:1000]
        bad = publish_version(tmp_path, "room", lambda path: path.write_bytes(half))
        _until(lambda: "ONNX" in _index(client).get(("room", "2"), {}).get("reason", ""), "version 2 to fail")
        row = _index(client)[("room", "2")]
        assert (row["state"], row["reason"]) == (
            "UNAVAILABLE",
            f"{bad} is a truncated or corrupted ONNX file (1000 bytes could not be parsed); copy or export it again",
        )
        assert _index(client)[("room", "1")]["state"] == "READY"
        for model in ("room", "arm"):
            resp = client.post("/act", json={"observations": OBS, "model": model})
            assert resp.status_code == 200, resp.text
            assert resp.json()["version"] == 1
        assert client.get("/readyz").status_code == 200
        assert client.get("/v2/models/room/versions/2/ready").status_code == 503


def test_several_models_behind_one_act(tmp_path: Path, tiny_models):
    shutil.copyfile(tiny_models["irvs"], tmp_path / "room.onnx")
    shutil.copyfile(tiny_models["bc"], tmp_path / "arm.onnx")
    with repository_server(tmp_path, api_key="k", model_control_mode="explicit", load_model=["*"]) as server:
        with server.client() as bare:
            # Load and unload are behind the key like every other non-probe route.
            assert bare.post("/v2/repository/models/arm/unload").status_code == 401
            assert bare.get("/readyz").json() == {"status": "ready", "model": "", "models": ["arm", "room"]}
        with server.client(headers={"Authorization": "Bearer k"}) as client:
            resp = client.post("/act", json={"observations": OBS})
            assert resp.status_code == 422
            assert (
                resp.json()["error"]
                == "this service serves several models (arm, room); name one with 'model'"
            )
            answer = client.post("/act", json={"observations": OBS, "model": "arm", "seed": 1}).json()
            assert (answer["model"], answer["version"], answer["energies"]) == ("arm", 1, None)
            assert client.post("/act", json={"observations": OBS, "model": "room"}).json()["energies"]
            resp = client.post("/act", json={"observations": OBS, "model": "room", "version": 2})
            assert (
                resp.status_code == 404 and "version 2 of model 'room' is not ready" in resp.json()["error"]
            )
            assert client.post("/act", json={"observations": OBS, "model": "no/pe"}).status_code == 422
            assert client.post("/v2/repository/models/no%20pe/load").status_code == 422
            assert client.get("/v1/model", params={"model": "arm"}).json()["algorithm"] == "bc"
            assert client.get("/v1/model").status_code == 422
            text = client.get("/metrics").text
            assert has_metric(
                text, "irvs_requests_total", endpoint="/act", model="arm", version="1", status="200"
            )
            assert has_metric(text, "irvs_batch_rows_count", model="room", version="1")
            assert client.post("/v2/repository/models/arm/unload").status_code == 200
            resp = client.post("/act", json={"observations": OBS})
            assert resp.status_code == 200 and resp.json()["model"] == "room"
            assert client.post("/v2/repository/models/arm/load").status_code == 200
            assert client.get("/v2/models/arm/ready").status_code == 200


def test_each_model_on_its_own_zenoh_keys(tmp_path: Path, tiny_models):
    shutil.copyfile(tiny_models["irvs"], tmp_path / "room.onnx")
    shutil.copyfile(tiny_models["bc"], tmp_path / "arm.onnx")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with repository_server(tmp_path, no_zenoh=False, zenoh_listen=[endpoint]):
        config = zenoh.Config()
        config.insert_json5("connect/endpoints", json.dumps([endpoint]))
        config.insert_json5("scouting/multicast/enabled", "false")
        session = zenoh.open(config)
        try:
            for name, algorithm in (("room", "irvs"), ("arm", "bc")):
                (reply,) = zenoh_get(
                    session, f"irvs/{name}/act", json.dumps({"observations": OBS, "version": 1})
                )
                body = json.loads(reply.ok.payload.to_string())
                assert (body["model"], body["version"]) == (name, 1)
                (card,) = zenoh_get(session, f"irvs/{name}/model")
                assert json.loads(card.ok.payload.to_string())["algorithm"] == algorithm
            (reply,) = zenoh_get(session, "irvs/arm/act", json.dumps({"observations": OBS, "version": 3}))
            error = json.loads(reply.err.payload.to_string())
            assert error["status"] == 404 and "version 3 of model 'arm' is not ready" in error["error"]
            (reply,) = zenoh_get(session, "irvs/arm/act", json.dumps({"observations": OBS, "model": "room"}))
            assert "this key serves model 'arm'" in json.loads(reply.err.payload.to_string())["error"]
        finally:
            session.close()
