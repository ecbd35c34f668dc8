"""The Zenoh channel against real Zenoh peers on loopback: pub-sub and query through the same batcher as HTTP."""

from __future__ import annotations

import json
import queue
import time
from collections.abc import Iterator

import pytest
import zenoh

from tests.service.conftest import LIMIT_S, LiveServer, free_port, live_server, zenoh_get


@pytest.fixture(scope="module")
def zenoh_server(tiny_models) -> Iterator[tuple[LiveServer, zenoh.Session]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with live_server(
        tiny_models["irvs"], no_zenoh=False, zenoh_listen=[endpoint], max_delay_ms=5.0
    ) as server:
        config = zenoh.Config()
        config.insert_json5("connect/endpoints", json.dumps([endpoint]))
        config.insert_json5("scouting/multicast/enabled", "false")
        session = zenoh.open(config)
        try:
            yield server, session
        finally:
            session.close()


def _query(session: zenoh.Session, key: str, payload: str) -> tuple[bool, dict]:
    replies = zenoh_get(session, key, payload)
    assert len(replies) == 1, f"expected one reply on {key}, got {len(replies)}"
    reply = replies[0]
    if reply.ok is not None:
        return True, json.loads(reply.ok.payload.to_string())
    return False, json.loads(reply.err.payload.to_string())


def test_query_answers_and_malformed_query_gets_an_error_reply(zenoh_server):
    server, session = zenoh_server
    key = f"irvs/{server.settings.served_name}/act"
    ok, body = _query(session, key, json.dumps({"observations": [[0.1, 0.2], [0.3, 0.4]], "seed": 2}))
    assert ok and len(body["actions"]) == 2 and len(body["returns"]) == 2
    # Same schema and the same batcher as HTTP: the same seed gives the HTTP answer.
    with server.client() as client:
        http = client.post("/act", json={"observations": [[0.1, 0.2], [0.3, 0.4]], "seed": 2}).json()
    assert body["actions"] == http["actions"]
    for bad, fragment in (
        ("not json", "not valid JSON"),
        ('{"observations": [[1.0]]}', "[B, 2]"),
        ("", "empty"),
    ):
        ok, err = _query(session, key, bad)
        assert not ok and err["status"] == 422 and fragment in err["error"], err
    ok, body = _query(session, key, json.dumps({"observations": [[0.0, 0.0]]}))
    assert ok and len(body["actions"]) == 1


def test_pub_sub_answers_per_client_and_survives_a_malformed_payload(zenoh_server):
    server, session = zenoh_server
    name = server.settings.served_name
    answers: queue.Queue = queue.Queue()

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if "/obs/" not in key:  # our own requests match the wildcard too
            answers.put((key, json.loads(sample.payload.to_string())))

    sub = session.declare_subscriber(f"irvs/{name}/*/robot1", on_sample)
    try:
        # The subscription has reached the service (and its answers reach us) once a probe is answered.
        end = time.monotonic() + LIMIT_S
        probe = json.dumps({"observations": [[0.0, 0.0]], "id": "probe"})
        while True:
            session.put(f"irvs/{name}/obs/robot1", probe)
            try:
                answers.get(timeout=0.5)
                break
            except queue.Empty:
                assert time.monotonic() < end, "no answer to a probe on the subscribed key"
        session.put(f"irvs/{name}/obs/robot1", '{"observations": [[0.0, NaN]], "id": "bad"}')
        session.put(f"irvs/{name}/obs/robot1", "{oops")
        for i in range(3):
            session.put(
                f"irvs/{name}/obs/robot1", json.dumps({"observations": [[0.1 * i, 0.0]], "id": f"r{i}"})
            )
        got: list[tuple[str, dict]] = []
        while len(got) < 5:  # late answers to extra probes are left out
            key, body = answers.get(timeout=LIMIT_S)
            if body.get("id") != "probe":
                got.append((key, body))
    finally:
        sub.undeclare()
    errors = [body for key, body in got if key == f"irvs/{name}/error/robot1"]
    acts = [body for key, body in got if key == f"irvs/{name}/act/robot1"]
    assert len(errors) == 2 and {e["status"] for e in errors} == {422}
    assert {e["id"] for e in errors} == {"bad", None} and any("NaN" in e["error"] for e in errors)
    assert sorted(a["id"] for a in acts) == ["r0", "r1", "r2"]
    assert all(len(a["actions"]) == 1 and a["model"] == name for a in acts)


def test_the_model_card_is_served_over_zenoh_as_over_http(zenoh_server):
    from clients.zenoh_policy import ZenohPolicy

    server, session = zenoh_server
    ok, card = _query(session, f"irvs/{server.settings.served_name}/model", "")
    with server.client() as client:
        assert ok and card == client.get("/v1/model").json()
    # The client's card() finds the same one (and retries until the service is matched on a fresh session).
    endpoint = server.settings.zenoh_listen[0]
    with ZenohPolicy(server.settings.served_name, connect=endpoint, deadline=LIMIT_S) as policy:
        assert policy.card() == card
    from clients.errors import PolicyConnectionError

    with (
        ZenohPolicy("no-such-model", connect=endpoint, deadline=1) as policy,
        pytest.raises(PolicyConnectionError, match="no irvs-service answered"),
    ):
        policy.card()
