"""Stock KServe v2 clients with their default settings against a real uvicorn: tritonclient's HTTP client (sync,
geventhttpclient) and its asyncio client (aiohttp) get the actions /act gives for the same seed; the binary
tensor extension and the protocol's standard parameters are understood."""

from __future__ import annotations

import asyncio
import json

import httpx
import numpy as np
import pytest

tritonhttp = pytest.importorskip("tritonclient.http")
tritonaio = pytest.importorskip("tritonclient.http.aio")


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
