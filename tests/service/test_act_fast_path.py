"""`ActFastPath`: POST /act answered without FastAPI's routing answers exactly as the FastAPI route does, and hands
every request it does not take as sent to that route with its body intact."""

from __future__ import annotations

import asyncio
import json
import time

import pytest

from service.routes.act import ActFastPath

OBS = [[0.25, -0.5]]
# (body, extra headers): each answered once by the fast path (application/json) and once by the FastAPI route
# (a +json content type, which the fast path leaves to the route and FastAPI parses as JSON).
CASES = [
    ({"observations": OBS, "seed": 3, "num_samples": 8, "steps": 5, "id": "a"}, {}),
    ({"observations": OBS * 3, "seed": 4, "eta_inv": 2.0}, {}),
    ({"observations": OBS, "seed": 5, "steps": 3}, {"x-session-id": "cell-7"}),
    ({"observations": [[0.0, 0.0, 0.0]]}, {}),  # refused by the runtime (422 with the card's shape)
    ({"observations": OBS, "steps": 5000}, {}),  # refused by the schema
    ({"observations": OBS, "temperature": 1}, {}),
    ({"observations": OBS}, {"x-session-id": "s" * 300}),  # a session header that does not validate
    ('{"observations": [[0.0, NaN]]}', {}),  # Python's JSON reads NaN; the schema's finite check refuses it
    ("{not json", {}),
]


def _post(client, body, headers: dict[str, str], content_type: str):
    content = body if isinstance(body, str) else json.dumps(body)
    return client.post("/act", content=content, headers={"content-type": content_type, **headers})


def _comparable(resp) -> tuple[int, dict]:
    answer = resp.json()
    answer.pop("timing", None)  # queue and sampler times differ from one request to the next
    return resp.status_code, answer


@pytest.mark.parametrize(("body", "headers"), CASES)
def test_fast_path_answers_as_the_route(irvs_server, body, headers):
    with irvs_server.client() as client:
        fast = _post(client, body, headers, "application/json")
        route = _post(client, body, headers, "application/vnd.irvs+json")
    assert _comparable(fast) == _comparable(route), (fast.text, route.text)
    assert fast.headers["content-type"] == route.headers["content-type"]
    assert "Traceback" not in fast.text


def _call(app, body: bytes, content_type: bytes = b"application/json", path: str = "/act"):
    """One ASGI call of ActFastPath around a recording inner app; returns (what the inner app saw, sent)."""
    seen: list[bytes] = []
    sent: list[dict] = []

    async def inner(scope, receive, send):
        seen.append((await receive())["body"])
        await send({"type": "http.response.start", "status": 299, "headers": []})
        await send({"type": "http.response.body", "body": b""})

    messages = [{"type": "http.request", "body": body, "more_body": False}]

    async def receive():
        if messages:
            return messages.pop()
        await asyncio.Event().wait()  # the client stays connected: nothing more to read

    async def send(message):
        sent.append(message)

    scope = {
        "type": "http",
        "method": "POST",
        "path": path,
        "headers": [(b"content-type", content_type)],
        "app": app,
    }
    asyncio.run(ActFastPath(inner)(scope, receive, send))
    return seen, sent


def test_valid_requests_skip_the_route_and_the_rest_reach_it_with_their_body(irvs_server):
    app = irvs_server.app
    good = json.dumps({"observations": OBS, "seed": 1}).encode()
    seen, sent = _call(app, good)
    assert seen == [] and sent[0]["status"] == 200
    assert len(json.loads(sent[1]["body"])["actions"]) == 1
    for body, content_type, path in [
        (b'{"observations": [[0.0, NaN]]}', b"application/json", "/act"),
        (good, b"text/plain", "/act"),
        (good, b"application/json", "/act/"),
    ]:
        seen, sent = _call(app, body, content_type, path)
        assert seen == [body] and sent[0]["status"] == 299


def test_only_a_deadline_answer_sets_the_answer_reserve_once_it_is_sent(tiny_models):
    from tests.service.conftest import live_server

    with live_server(tiny_models["irvs"]) as server, server.client() as client:
        batcher = server.runtime.batcher
        row = [0.0] * server.runtime.model.card.obs_dim
        assert client.post("/act", json={"observations": [row], "seed": 0}).status_code == 200
        assert batcher.answer_reserve_s == 0.0  # no deadline: nothing to reserve for
        answer = client.post("/act", json={"observations": [row], "seed": 0, "deadline_ms": 60_000})
        assert answer.status_code == 200, answer.text
        # The service measures right after handing the answer to the socket, which the client may read first.
        waited = time.monotonic() + 30
        while batcher.answer_reserve_s == 0.0 and time.monotonic() < waited:
            time.sleep(0.01)
        assert batcher.answer_reserve_s > 0.0
