"""Limits and give-ups at the edges: a streamed (chunked) body past the limit, a Zenoh payload past the limit,
and a request whose caller cancelled it before the worker took it."""

from __future__ import annotations

import json
from collections.abc import Iterator

import numpy as np
import zenoh

from service.batcher import Batcher
from service.model import load_model
from service.protocol.keys import MAX_PAYLOAD_BYTES, ZenohKeys
from service.protocol.sampler import SamplerSpec
from service.protocol.zenoh_config import zenoh_config
from service.sampler import Sampler
from tests.service.conftest import free_port, live_server, zenoh_get

LIMIT = 4096


def _chunks(body: bytes, size: int = 512) -> Iterator[bytes]:
    for start in range(0, len(body), size):
        yield body[start : start + size]


def test_a_streamed_body_past_the_limit_gets_413_and_one_within_it_is_served(tiny_models):
    ok = json.dumps({"observations": [[0.0, 0.0]]}).encode()
    big = json.dumps({"observations": [[0.0, 0.0]] * 1000}).encode()
    assert len(ok) < LIMIT < len(big)
    with live_server(tiny_models["irvs"], max_body_bytes=LIMIT) as server, server.client() as client:
        headers = {"content-type": "application/json"}
        # A generator body goes out chunked, without Content-Length: the limit must count what streams in.
        refused = client.post("/act", content=_chunks(big), headers=headers)
        assert "content-length" not in refused.request.headers
        assert refused.status_code == 413 and "exceeds" in refused.json()["error"]
        served = client.post("/act", content=_chunks(ok), headers=headers)
        assert served.status_code == 200 and len(served.json()["actions"]) == 1


def test_a_zenoh_payload_past_the_limit_gets_an_error_reply(tiny_models):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with live_server(tiny_models["irvs"], no_zenoh=False, zenoh_listen=[endpoint]) as server:
        keys = ZenohKeys(server.settings.served_name)
        with zenoh.open(zenoh_config(connect=[endpoint])) as session:
            big = b'{"observations": [[' + b"0.0, " * (MAX_PAYLOAD_BYTES // 5) + b"0.0]]}"
            assert len(big) > MAX_PAYLOAD_BYTES
            replies = zenoh_get(session, keys.query, big)
            assert len(replies) == 1 and replies[0].err is not None
            error = json.loads(replies[0].err.payload.to_string())
            assert error["status"] == 422 and f"exceeds {MAX_PAYLOAD_BYTES} bytes" in error["error"]
            # The service goes on serving.
            (reply,) = zenoh_get(session, keys.query, json.dumps({"observations": [[0.0, 0.0]]}))
            assert reply.ok is not None and len(json.loads(reply.ok.payload.to_string())["actions"]) == 1


def test_a_cancelled_request_is_skipped_and_the_others_are_served(tiny_models):
    sampler = Sampler(load_model(tiny_models["irvs"], threads=1))
    spec = SamplerSpec(steps=3, num_samples=4)
    batcher = Batcher(sampler, max_batch=64, max_delay_s=0.0, queue_limit=10)
    batcher.accept()  # queue before the worker runs, so all three wait together
    first = batcher.submit(np.zeros((2, 2), np.float32), spec, seed=0).future
    cancelled = batcher.submit(np.zeros((5, 2), np.float32), spec, seed=1).future
    last = batcher.submit(np.zeros((3, 2), np.float32), spec, seed=2).future
    assert cancelled.cancel()
    batcher.start()
    try:
        outs = [first.result(timeout=120), last.result(timeout=120)]
    finally:
        assert batcher.stop()
    assert cancelled.cancelled()
    # One call for the two live requests: the cancelled one's 5 rows were not sampled.
    assert [o.batch_rows for o in outs] == [5, 5]
    assert [o.result.actions.shape for o in outs] == [(2, 2), (3, 2)]
