"""POST /act, /v1/model, health, metrics and KServe v2 against a real uvicorn serving a tiny exported model."""

from __future__ import annotations

import asyncio
import threading
import time

import httpx
import numpy as np
import pytest

from service.protocol.card import ModelCard
from tests.prometheus import has_metric, metric
from tests.service.conftest import live_server


def _obs(card: ModelCard, rows: int, seed: int = 0) -> list[list[float]]:
    rng = np.random.default_rng(seed)
    mean, std = np.asarray(card.obs_mean), np.asarray(card.obs_std)
    return (mean + std * rng.standard_normal((rows, card.obs_dim))).tolist()


def _metric(text: str, name: str) -> float:
    assert has_metric(text, name), f"{name} not in /metrics"
    return metric(text, name)


@pytest.mark.parametrize("algo", ["irvs", "ibc", "bc", "rvs", "rvs-target"])
def test_act_gives_raw_actions_within_bounds_for_every_algorithm(tiny_models, algo):
    with live_server(tiny_models[algo]) as server, server.client() as client:
        card = ModelCard.model_validate(client.get("/v1/model").json())
        assert card.algorithm == algo
        resp = client.post("/act", json={"observations": _obs(card, 3), "seed": 1})
        assert resp.status_code == 200, resp.text
        body = resp.json()
        actions = np.asarray(body["actions"])
        assert actions.shape == (3, card.act_dim)
        assert (actions >= np.asarray(card.action_low) - 1e-6).all()
        assert (actions <= np.asarray(card.action_high) + 1e-6).all()
        assert body["model"] == algo and body["timing"]["sampler_ms"] >= 0
        if card.uses_return:
            returns = np.asarray(body["returns"])
            assert returns.shape == (3,)
            assert (returns >= card.returns.low - 1e-5).all() and (returns <= card.returns.high + 1e-5).all()
        else:
            assert body["returns"] is None
        assert (body["energies"] is not None) == card.is_energy_model


def test_same_seed_same_action_other_seed_other_action(irvs_server):
    card = irvs_server.runtime.model.card
    obs = _obs(card, 4)
    with irvs_server.client() as client:
        one = client.post(
            "/act", json={"observations": obs, "seed": 7, "num_samples": 16, "steps": 20}
        ).json()
        two = client.post(
            "/act", json={"observations": obs, "seed": 7, "num_samples": 16, "steps": 20}
        ).json()
        other = client.post(
            "/act", json={"observations": obs, "seed": 8, "num_samples": 16, "steps": 20}
        ).json()
    assert one["actions"] == two["actions"] and one["energies"] == two["energies"]
    assert one["actions"] != other["actions"]


def test_64_concurrent_requests_are_all_answered_and_merged(irvs_server):
    card = irvs_server.runtime.model.card
    before = _metric(irvs_server.runtime.metrics.render().decode(), "irvs_batch_requests_count")

    async def fire() -> list[httpx.Response]:
        async with httpx.AsyncClient(base_url=irvs_server.url, timeout=120) as client:
            return await asyncio.gather(
                *(
                    client.post("/act", json={"observations": _obs(card, 1, seed=i), "seed": i})
                    for i in range(64)
                )
            )

    responses = asyncio.run(fire())
    assert [r.status_code for r in responses] == [200] * 64
    # Each answer is the one its seed gives alone: merging does not mix requests up.
    with irvs_server.client() as client:
        alone = client.post("/act", json={"observations": _obs(card, 1, seed=5), "seed": 5}).json()
    assert responses[5].json()["actions"] == alone["actions"]
    assert max(r.json()["timing"]["batch_rows"] for r in responses) > 1
    with irvs_server.client() as client:
        text = client.get("/metrics").text
    calls = _metric(text, "irvs_batch_requests_count") - before
    # 64 requests (+1 alone) took fewer sampler calls than requests.
    assert calls < 40, f"64 concurrent requests took {calls} sampler calls"
    assert has_metric(
        text,
        "irvs_requests_total",
        endpoint="/act",
        status="200",
        model=irvs_server.runtime.name,
        version="1",
    )
    assert "irvs_queue_depth" in text and "irvs_sampler_seconds_bucket" in text


def test_model_card_health_and_kserve_metadata(irvs_server):
    name = irvs_server.settings.served_name
    with irvs_server.client() as client:
        assert client.get("/healthz").json() == {"status": "alive"}
        assert client.get("/readyz").status_code == 200
        assert client.get("/v2/health/live").json() == {"live": True}
        assert client.get("/v2/health/ready").json() == {"ready": True}
        meta = client.get(f"/v2/models/{name}").json()
        assert meta["inputs"] == [{"name": "obs", "datatype": "FP32", "shape": [-1, 2]}]
        assert [o["name"] for o in meta["outputs"]] == ["action", "return", "energy"]
        assert client.get(f"/v2/models/{name}/ready").json()["ready"] is True
        assert client.get("/openapi.json").status_code == 200


def test_kserve_infer_gives_shapes_and_follows_parameters(irvs_server):
    card = irvs_server.runtime.model.card
    name = irvs_server.settings.served_name
    obs = np.asarray(_obs(card, 2), dtype=np.float32)
    request = {
        "id": "abc",
        "inputs": [
            {"name": "obs", "shape": [2, card.obs_dim], "datatype": "FP32", "data": obs.ravel().tolist()}
        ],
        "parameters": {"seed": 3, "num_samples": 8, "steps": 10},
    }
    with irvs_server.client() as client:
        resp = client.post(f"/v2/models/{name}/infer", json=request)
        act = client.post(
            "/act", json={"observations": obs.tolist(), "seed": 3, "num_samples": 8, "steps": 10}
        )
    assert resp.status_code == 200, resp.text
    body = resp.json()
    assert body["model_name"] == name and body["id"] == "abc"
    outputs = {o["name"]: o for o in body["outputs"]}
    assert outputs["action"]["shape"] == [2, card.act_dim] and outputs["action"]["datatype"] == "FP32"
    assert outputs["return"]["shape"] == [2] and outputs["energy"]["shape"] == [2]
    np.testing.assert_allclose(
        np.reshape(outputs["action"]["data"], (2, -1)), act.json()["actions"], rtol=1e-6
    )


BAD_ACT = [
    ({"observations": [[0.0, 0.0, 0.0]]}, 422, "observations must be [B, 2]"),
    ('{"observations": [[0.0, NaN]]}', 422, "NaN or Inf"),
    ('{"observations": [[0.0, Infinity]]}', 422, "NaN or Inf"),
    ({"observations": []}, 422, "empty"),
    ({"observations": [[0.0, 1.0]] * 65}, 422, "at most 64 observation rows"),
    ({"observations": [[0.0, 1.0], [0.0]]}, 422, "rows differ in length"),
    ({"observations": [[0.0, "x"]]}, 422, "observations.0.1"),
    ({"observations": [[0.0, 1.0]], "steps": 5000}, 422, "steps"),
    ({"observations": [[0.0, 1.0]], "num_samples": 0}, 422, "num_samples"),
    ({"observations": [[0.0, 1.0]], "eta_inv": -1}, 422, "eta_inv"),
    ({"observations": [[0.0, 1.0]], "select": "best"}, 422, "select"),
    ({"observations": [[0.0, 1.0]], "temperature": 1}, 422, "unknown field 'temperature'"),
    ({"obs": [[0.0, 1.0]]}, 422, "observations is required"),
    ("{not json", 422, "not valid JSON"),
    ("", 422, "the request is empty; send a JSON object with observations"),
]


@pytest.mark.parametrize(("body", "status", "fragment"), BAD_ACT)
def test_bad_act_requests_get_status_and_message_and_server_keeps_serving(
    irvs_server, body, status, fragment
):
    with irvs_server.client() as client:
        if isinstance(body, str):
            resp = client.post("/act", content=body, headers={"content-type": "application/json"})
        else:
            resp = client.post("/act", json=body)
        assert resp.status_code == status, resp.text
        assert fragment in resp.json()["error"], resp.json()
        assert "Traceback" not in resp.text
        assert client.post("/act", json={"observations": [[0.0, 1.0]]}).status_code == 200


def test_oversized_body_gets_413_and_other_model_404(irvs_server):
    name = irvs_server.settings.served_name
    big = b'{"observations": [[' + b"0.0," * 1_200_000 + b"0.0]]}"
    with irvs_server.client() as client:
        resp = client.post("/act", content=big, headers={"content-type": "application/json"})
        assert resp.status_code == 413 and "exceeds" in resp.json()["error"]
    with irvs_server.client() as client:
        resp = client.post("/v2/models/other/infer", json={"inputs": []})
        assert resp.status_code == 404 and name in resp.json()["error"]
        assert client.get("/v2/models/other").status_code == 404
        bad = {"inputs": [{"name": "obs", "shape": [1, 3], "datatype": "FP32", "data": [0, 0, 0]}]}
        resp = client.post(f"/v2/models/{name}/infer", json=bad)
        assert resp.status_code == 422 and "[B, 2]" in resp.json()["error"]
        bad = {"inputs": [{"name": "x", "shape": [1, 2], "datatype": "FP32", "data": [0, 0]}]}
        assert "named 'obs'" in client.post(f"/v2/models/{name}/infer", json=bad).json()["error"]
        bad = {
            "inputs": [{"name": "obs", "shape": [1, 2], "datatype": "FP32", "data": [0, 0]}],
            "parameters": {"steps": -1},
        }
        assert "parameters.steps" in client.post(f"/v2/models/{name}/infer", json=bad).json()["error"]
        assert client.post("/act", json={"observations": [[0.0, 1.0]]}).status_code == 200


def test_queue_limit_answers_503_with_retry_after_at_once(tiny_models):
    # One row per call and a queue of 2: a burst of slow requests overflows at once.
    with live_server(tiny_models["irvs"], max_batch=1, queue_limit=2, max_delay_ms=0) as server:
        card = server.runtime.model.card
        slow = {"observations": _obs(card, 1), "num_samples": 2048, "steps": 300}
        results: list[httpx.Response] = []

        def call() -> None:
            with server.client() as client:
                results.append(client.post("/act", json=slow))

        threads = [threading.Thread(target=call) for _ in range(8)]
        for t in threads:
            t.start()
        # /healthz answers while the sampler works (it runs off the event loop): asked once the queue is full,
        # two sampler calls of work behind the one in progress, it is answered before they all finish.
        end = time.monotonic() + 180
        while server.runtime.batcher.depth < 2 and time.monotonic() < end:
            time.sleep(0.005)
        with server.client() as client:
            assert client.get("/healthz").status_code == 200
            assert len(results) < 8
        for t in threads:
            t.join(600)  # a hang guard: three slow calls take minutes on a loaded machine
        codes = sorted(r.status_code for r in results)
        assert len(codes) == 8 and 503 in codes and 200 in codes and set(codes) <= {200, 503}, codes
        refused = next(r for r in results if r.status_code == 503)
        assert refused.headers["retry-after"] == "1" and "queue is full" in refused.json()["error"]
        # Refused at once, not after waiting in the queue: a refusal arrived before the last served answer (a
        # refusal that waited its turn would come after everything queued before it was served).
        order = [r.status_code for r in results]
        assert order.index(503) < len(order) - 1 - order[::-1].index(200), order
        with server.client() as client:
            assert client.post("/act", json={"observations": _obs(card, 1)}).status_code == 200
            assert has_metric(client.get("/metrics").text, "irvs_rejected_total", reason="queue_full")


def test_api_key_guards_everything_but_health(tiny_models):
    with live_server(tiny_models["bc"], api_key="s3cret") as server, server.client() as client:
        act = {"observations": [[0.0, 0.0]]}
        assert client.post("/act", json=act).status_code == 401
        wrong = client.post("/act", json=act, headers={"Authorization": "Bearer nope"})
        assert wrong.status_code == 401 and "not valid" in wrong.json()["error"]
        ok = client.post("/act", json=act, headers={"Authorization": "Bearer s3cret"})
        assert ok.status_code == 200
        for path in ("/v1/model", "/metrics", "/v2/models/bc"):
            assert client.get(path).status_code == 401, path
        for path in ("/healthz", "/readyz", "/v2/health/live", "/v2/health/ready", "/openapi.json"):
            assert client.get(path).status_code == 200, path
        # Default deny: an unknown path needs the key too, and the key is checked before any body is read.
        assert client.get("/no-such-route").status_code == 401
        huge = client.post("/act", content=b"x" * (server.settings.max_body_bytes + 1))
        assert huge.status_code == 401 and huge.headers["www-authenticate"] == "Bearer"
        assert "Authorization: Bearer" in huge.json()["error"]
