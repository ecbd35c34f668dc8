"""Stock KServe v2 clients with their default settings against a real uvicorn: tritonclient's HTTP client (sync,
geventhttpclient), its asyncio client (aiohttp) and the kserve Python client's InferenceRESTClient (httpx) get the
actions /act gives for the same seed; the binary tensor extension and the protocol's standard parameters are
understood.

The kserve client lives in a folder of its own (tests/service/kserve_client.py), filled once per machine: the test
skips only when pip cannot reach the package index to fill it; any other install failure is an error."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.service import kserve_client

tritonhttp = pytest.importorskip("tritonclient.http")
tritonaio = pytest.importorskip("tritonclient.http.aio")

KSERVE_PROBE = Path(__file__).with_name("kserve_rest_probe.py")


def _obs(card, rows: int = 3) -> np.ndarray:
    rng = np.random.default_rng(0)
    return (
        np.asarray(card.obs_mean) + np.asarray(card.obs_std) * rng.standard_normal((rows, card.obs_dim))
    ).astype(np.float32)


def _act(server, obs: np.ndarray, seed: int) -> dict:
    with server.client() as client:
        resp = client.post("/act", json={"observations": obs.tolist(), "seed": seed})
    assert resp.status_code == 200, resp.text
    return resp.json()


def test_tritonclient_sync_with_defaults_gets_the_actions_of_act(irvs_server):
    card = irvs_server.runtime.model.card
    obs = _obs(card)
    want = _act(irvs_server, obs, seed=3)
    client = tritonhttp.InferenceServerClient(url=irvs_server.url.removeprefix("http://"))
    try:
        assert client.is_server_live() and client.is_server_ready()
        assert client.is_model_ready("irvs")
        meta = client.get_model_metadata("irvs")
        assert meta["inputs"][0] == {"name": "obs", "datatype": "FP32", "shape": [-1, card.obs_dim]}
        config = client.get_model_config("irvs")
        assert config["input"][0]["dims"] == [-1, card.obs_dim]
        assert client.get_model_repository_index()[0]["state"] == "READY"
        tensor = tritonhttp.InferInput("obs", list(obs.shape), "FP32")
        tensor.set_data_from_numpy(obs)  # binary by default; no outputs named: every output binary
        result = client.infer("irvs", [tensor], parameters={"seed": 3})
        np.testing.assert_array_equal(
            result.as_numpy("action"), np.asarray(want["actions"], dtype=np.float32)
        )
        np.testing.assert_array_equal(
            result.as_numpy("return"), np.asarray(want["returns"], dtype=np.float32)
        )
        np.testing.assert_array_equal(
            result.as_numpy("energy"), np.asarray(want["energies"], dtype=np.float32)
        )
        # JSON tensors both ways, one output asked for by name, and the standard timeout parameter.
        tensor.set_data_from_numpy(obs, binary_data=False)
        result = client.infer(
            "irvs",
            [tensor],
            outputs=[tritonhttp.InferRequestedOutput("action", binary_data=False)],
            parameters={"seed": 3},
            timeout=60_000_000,
        )
        np.testing.assert_array_equal(
            result.as_numpy("action"), np.asarray(want["actions"], dtype=np.float32)
        )
        assert result.as_numpy("energy") is None
        with pytest.raises(tritonhttp.InferenceServerException, match="not served here"):
            client.infer("nope", [tensor])
    finally:
        client.close()


def test_tritonclient_aio_with_defaults_gets_the_actions_of_act(irvs_server):
    card = irvs_server.runtime.model.card
    obs = _obs(card, rows=2)
    want = _act(irvs_server, obs, seed=11)

    async def ask() -> np.ndarray:
        client = tritonaio.InferenceServerClient(url=irvs_server.url.removeprefix("http://"))
        try:
            assert await client.is_model_ready("irvs")
            tensor = tritonaio.InferInput("obs", list(obs.shape), "FP32")
            tensor.set_data_from_numpy(obs)
            result = await client.infer("irvs", [tensor], parameters={"seed": 11})
            return result.as_numpy("action")
        finally:
            await client.close()

    np.testing.assert_array_equal(asyncio.run(ask()), np.asarray(want["actions"], dtype=np.float32))


@pytest.fixture(scope="module")
def kserve_folder() -> Path:
    try:
        return kserve_client.install()
    except kserve_client.IndexUnreachable as exc:
        pytest.skip(f"the kserve client is not installed and the package index is out of reach: {exc}")


def test_kserve_rest_client_with_defaults_gets_the_actions_of_act(irvs_server, kserve_folder):
    obs = _obs(irvs_server.runtime.model.card, rows=3)
    want = _act(irvs_server, obs, seed=7)
    args = [str(KSERVE_PROBE), irvs_server.url, "irvs", "7", json.dumps(obs.tolist())]
    # A hang guard, not a speed bar: the probe's own client times out after 60 s per call.
    done = kserve_client.run_with_client(kserve_folder, args, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    got = json.loads(done.stdout.splitlines()[-1])
    assert got["live"] and got["ready"] and got["model_ready"]
    assert got["model_name"] == "irvs"
    for output, field in (("action", "actions"), ("return", "returns"), ("energy", "energies")):
        np.testing.assert_array_equal(
            np.asarray(got["outputs"][output], dtype=np.float32), np.asarray(want[field], dtype=np.float32)
        )
    # The output asked for by name as binary data: the same actions, out of the answer's binary half.
    assert list(got["binary_outputs"]) == ["action"]
    np.testing.assert_array_equal(
        np.asarray(got["binary_outputs"]["action"], dtype=np.float32),
        np.asarray(want["actions"], dtype=np.float32),
    )
    # What the default client sent: the binary tensor extension (JSON header + raw float32 rows) with its header.
    first = got["sent"][0]
    assert first["content_type"] == "application/octet-stream"
    assert int(first["header_length"]) + obs.nbytes == first["body_bytes"]
    assert got["id"] == first["id"]  # the request id the client generated comes back
    assert [r["status"] for r in got["received"]] == [200, 200, 404]
    assert got["received"][0]["header_length"] is None  # JSON outputs unless binary ones were asked for
    assert got["received"][1]["content_type"] == "application/octet-stream"
    assert int(got["received"][1]["header_length"]) > 0
    assert "not served here" in got["wrong_name"]


def test_kserve_errors_are_one_json_sentence(irvs_server):
    url = f"{irvs_server.url}/v2/models/irvs/infer"
    obs = np.zeros((1, irvs_server.runtime.model.card.obs_dim), dtype=np.float32)
    header = {
        "inputs": [
            {
                "name": "obs",
                "shape": [1, obs.shape[1]],
                "datatype": "FP32",
                "parameters": {"binary_data_size": 999},
            }
        ]
    }
    head = json.dumps(header).encode()
    cases = [
        (head + obs.tobytes(), {"Inference-Header-Content-Length": str(len(head))}, 422, "binary_data_size"),
        (head, {"Inference-Header-Content-Length": "99999"}, 422, "Inference-Header-Content-Length"),
        (b"{not json", {}, 422, "not valid JSON"),
        (json.dumps({"inputs": [{"name": "obs", "shape": [1, 2], "datatype": "FP32", "data": [0, 0]}], "parameters": {"sequence_id": 4}}).encode(), {}, 422, "stateless"),
        (json.dumps({"inputs": [{"name": "obs", "shape": [1, 2], "datatype": "FP32", "data": [0, 0]}], "parameters": {"steps": -1}}).encode(), {}, 422, "parameters.steps"),
    ]  # fmt: skip
    with httpx.Client(timeout=30) as client:
        for body, headers, status, words in cases:
            resp = client.post(url, content=body, headers=headers)
            assert resp.status_code == status, (resp.status_code, resp.text)
            assert words in resp.json()["error"]
        # The server keeps serving.
        ok = client.post(url, content=json.dumps({"inputs": [{"name": "obs", "shape": [1, 2], "datatype": "FP64", "data": [0, 0]}]}).encode())  # fmt: skip
        assert ok.status_code == 200 and ok.json()["outputs"][0]["name"] == "action"
