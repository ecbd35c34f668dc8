"""Warm-started chains: the session store's bounds, the sampler and batcher that use it, and the real HTTP path."""

from __future__ import annotations

import numpy as np
import pytest

from service.batcher import Batcher
from service.model import load_model
from service.protocol.sampler import SamplerSpec
from service.sampler import Sampler
from service.sessions import SessionConfig, SessionStore
from tests.service.conftest import live_server

SPEC = SamplerSpec(steps=5, num_samples=8)


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _chains(rows: int, kept: int, dim: int = 3, value: float = 0.0) -> np.ndarray:
    return np.full((rows, kept, dim), value, dtype=np.float32)


# ------------------------------------------------------------------------------------------------ store


def test_store_keeps_a_fraction_of_the_chains_best_first_and_only_for_the_same_shape():
    store = SessionStore(SessionConfig(keep=0.5))
    chains = np.arange(2 * 4 * 3, dtype=np.float32).reshape(2, 4, 3)
    store.put("a", chains)
    warm = store.warm("a", rows=2, chains=8, dim=3)
    assert warm is not None and warm.shape == (2, 4, 3)
    np.testing.assert_array_equal(warm, chains)
    # Fewer chains asked for: the best (first) ones only.
    np.testing.assert_array_equal(store.warm("a", rows=2, chains=4, dim=3), chains[:, :2])
    # Other rows or another chain dimension: cold.
    assert store.warm("a", rows=1, chains=8, dim=3) is None
    assert store.warm("a", rows=2, chains=8, dim=2) is None
    assert store.warm("b", rows=2, chains=8, dim=3) is None
    assert (store.hits, store.misses) == (2, 3)


def test_store_evicts_least_recently_used_past_its_bytes():
    one = _chains(1, 4).nbytes + 256  # an entry's bytes, bookkeeping included
    store = SessionStore(SessionConfig(max_bytes=3 * one))
    for key in "abc":
        store.put(key, _chains(1, 4))
    assert store.warm("a", 1, 8, 3) is not None  # "a" is now the most recently used
    store.put("d", _chains(1, 4))
    assert len(store) == 3 and store.evicted == 1 and store.nbytes == 3 * one
    assert store.warm("b", 1, 8, 3) is None  # the least recently used went first
    assert all(store.warm(key, 1, 8, 3) is not None for key in "acd")
    # An entry larger than the whole store is kept nowhere (and evicts nothing).
    store.put("huge", _chains(64, 64))
    assert store.warm("huge", 64, 128, 3) is None and len(store) == 3


def test_store_forgets_a_session_ttl_after_its_last_use():
    clock = Clock()
    store = SessionStore(SessionConfig(ttl_s=10.0), clock=clock)
    store.put("a", _chains(1, 4))
    store.put("b", _chains(1, 4))
    clock.now = 8.0
    assert store.warm("a", 1, 8, 3) is not None  # a use renews it
    clock.now = 15.0
    assert store.warm("b", 1, 8, 3) is None and store.expired == 1
    assert store.warm("a", 1, 8, 3) is not None
    clock.now = 26.0
    assert store.warm("a", 1, 8, 3) is None and len(store) == 0 and store.nbytes == 0


def test_config_refuses_what_cannot_work():
    for bad in ({"keep": 0.0}, {"keep": 1.5}, {"ttl_s": 0.0}, {"max_bytes": -1}):
        with pytest.raises(ValueError, match="sessions need"):
            SessionConfig(**bad)
    assert SessionConfig(keep=0.5).kept(8) == 4 and SessionConfig(keep=0.01).kept(8) == 1


# ------------------------------------------------------------------------------------- sampler, batcher


@pytest.fixture(scope="module")
def sampler(tiny_models) -> Sampler:
    return Sampler(load_model(tiny_models["irvs"], threads=1))


def _batcher(sampler: Sampler, keep: float = 0.5) -> Batcher:
    batcher = Batcher(
        sampler,
        max_batch=16,
        max_delay_s=0.0,
        queue_limit=16,
        sessions=SessionStore(SessionConfig(keep=keep)),
    )
    batcher.start()
    return batcher


def _episode(batcher: Batcher, session, seeds, obs) -> list[tuple[np.ndarray, int | None]]:
    out = []
    for seed in seeds:
        answer = batcher.submit(obs, SPEC, seed=seed, session=session).future.result(timeout=60)
        out.append((answer.result.actions, answer.warm_rows))
    return out


def test_same_seeds_and_session_give_the_same_actions_and_warm_starts_change_them(sampler):
    obs = np.array([[0.1, -0.2], [0.3, 0.4]], dtype=np.float32)
    seeds = [11, 12, 13, 14]
    first, second, cold = _batcher(sampler), _batcher(sampler), _batcher(sampler)
    try:
        one = _episode(first, "s", seeds, obs)
        two = _episode(second, "s", seeds, obs)
        none = _episode(cold, None, seeds, obs)
        # Another session on the same batcher behaves as the first did on its own.
        other = _episode(cold, "t", seeds, obs)
    finally:
        for batcher in (first, second, cold):
            assert batcher.stop()
    assert [warm for _, warm in one] == [0, 2, 2, 2] and [warm for _, warm in none] == [None] * 4
    assert [warm for _, warm in other] == [0, 2, 2, 2]
    for (a, _), (b, _), (c, _) in zip(one, two, other, strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    # The first request of a session starts cold: the same action as without one; later ones start elsewhere.
    np.testing.assert_array_equal(one[0][0], none[0][0])
    assert any(not np.array_equal(a, c) for (a, _), (c, _) in zip(one[1:], none[1:], strict=True))


def test_a_warm_start_with_no_steps_keeps_the_chosen_action(sampler):
    # Every chain warm and no Langevin step: the chains do not move, so the best of them at the same state is the
    # chain chosen last time, whatever the fresh draw was. This holds only if the chains make the whole trip.
    obs = np.array([[0.2, 0.1]], dtype=np.float32)
    batcher = _batcher(sampler, keep=1.0)
    try:
        first = batcher.submit(obs, SPEC, seed=1, session="k").future.result(timeout=60)
        again = batcher.submit(obs, SPEC.replace(steps=0), seed=2, session="k").future.result(timeout=60)
        cold = batcher.submit(obs, SPEC.replace(steps=0), seed=2).future.result(timeout=60)
    finally:
        assert batcher.stop()
    assert again.warm_rows == 1
    np.testing.assert_array_equal(again.result.actions, first.result.actions)
    assert not np.array_equal(cold.result.actions, first.result.actions)


def test_a_session_warm_starts_only_a_request_with_as_many_rows(sampler):
    batcher = _batcher(sampler)
    try:
        first = batcher.submit(np.zeros((2, 2), dtype=np.float32), SPEC, seed=0, session="r").future.result(
            timeout=60
        )
        other = batcher.submit(np.zeros((3, 2), dtype=np.float32), SPEC, seed=0, session="r").future.result(
            timeout=60
        )
        again = batcher.submit(np.zeros((3, 2), dtype=np.float32), SPEC, seed=0, session="r").future.result(
            timeout=60
        )
    finally:
        assert batcher.stop()
    # Three rows after two: cold, and the three-row chains replace the two-row ones.
    assert (first.warm_rows, other.warm_rows, again.warm_rows) == (0, 0, 3)


# ----------------------------------------------------------------------------------------------- HTTP


def test_http_sessions_by_body_and_header_through_the_real_server(tiny_models):
    obs = [[0.1, 0.2], [-0.3, 0.4]]
    body = {"observations": obs, "seed": 3, "steps": 5, "num_samples": 8}
    with live_server(tiny_models["irvs"], session_keep=1.0) as server, server.client() as client:
        first = client.post("/act", json={**body, "session": "robot-1"}).json()
        assert first["timing"]["warm_rows"] == 0
        second = client.post("/act", json={**body, "steps": 0}, headers={"X-Session-Id": "robot-1"}).json()
        assert second["timing"]["warm_rows"] == 2
        # No steps, every chain warm: the action chosen last time.
        assert second["actions"] == first["actions"]
        plain = client.post("/act", json=body).json()
        assert plain["timing"]["warm_rows"] is None and plain["timing"]["steps"] == 5
        # The body's id wins over the header's: "other" is new, so it starts cold.
        both = client.post("/act", json={**body, "session": "other"}, headers={"X-Session-Id": "robot-1"})
        assert both.json()["timing"]["warm_rows"] == 0
        for bad, headers, message in (
            ({"session": "has space"}, {}, "printable ASCII"),
            ({"session": ["a"]}, {}, "session"),
            ({}, {"X-Session-Id": "x" * 300}, "X-Session-Id"),
        ):
            resp = client.post("/act", json={**body, **bad}, headers=headers)
            assert resp.status_code == 422 and message in resp.json()["error"], resp.text
        assert client.get("/healthz").status_code == 200


def test_sessions_off_starts_every_request_cold(tiny_models):
    with live_server(tiny_models["irvs"], session_mb=0) as server, server.client() as client:
        for _ in range(2):
            resp = client.post("/act", json={"observations": [[0.0, 0.0]], "session": "s"}).json()
            assert resp["timing"]["warm_rows"] == 0
