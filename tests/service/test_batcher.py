"""The dynamic batcher on a real sampler: merging, carry-over, the queue bound, draining, failures."""

from __future__ import annotations

import time

import numpy as np
import pytest

from service.batcher import Batcher
from service.errors import Overloaded
from service.metrics import ServiceMetrics
from service.model import load_model
from service.protocol.sampler import SamplerSpec
from service.sampler import Sampler

SPEC = SamplerSpec(steps=5, num_samples=4)


@pytest.fixture(scope="module")
def sampler(tiny_models) -> Sampler:
    return Sampler(load_model(tiny_models["irvs"], threads=1))


def _obs(rows: int) -> np.ndarray:
    return np.zeros((rows, 2), dtype=np.float32)


def test_concurrent_jobs_merge_up_to_max_batch_and_each_gets_its_rows(sampler):
    batcher = Batcher(
        sampler, max_batch=8, max_delay_s=0.2, queue_limit=100, metrics=ServiceMetrics().version("m", 1)
    )
    batcher.accept()
    futures = [batcher.submit(_obs(3), SPEC, seed=i).future for i in range(5)]
    batcher.start()
    try:
        outs = [f.result(timeout=120) for f in futures]
    finally:
        assert batcher.stop()
    assert [o.result.actions.shape for o in outs] == [(3, 2)] * 5
    # 3-row jobs under an 8-row cap: two per call, the third carried into the next call.
    assert [o.batch_rows for o in outs] == [6, 6, 6, 6, 3]
    alone = sampler.sample(_obs(3), SPEC, seed=4)
    np.testing.assert_array_equal(outs[4].result.actions, alone.actions)


def test_different_sampler_settings_are_served_by_separate_calls(sampler):
    batcher = Batcher(sampler, max_batch=64, max_delay_s=0.2, queue_limit=100)
    batcher.accept()
    a = batcher.submit(_obs(1), SPEC, seed=1).future
    b = batcher.submit(_obs(1), SPEC.replace(num_samples=6), seed=1).future
    c = batcher.submit(_obs(1), SPEC.replace(eta_inv=3.0), seed=1).future
    batcher.start()
    try:
        outs = [f.result(timeout=120) for f in (a, b, c)]
    finally:
        batcher.stop()
    # a and c differ only in the tilt, which is per request: one call; b has other chains: its own call.
    assert [o.batch_rows for o in outs] == [2, 1, 2]


def test_full_queue_refuses_at_once_and_stop_drains_what_was_accepted(sampler):
    batcher = Batcher(
        sampler, max_batch=1, max_delay_s=0.0, queue_limit=3, metrics=ServiceMetrics().version("m", 1)
    )
    # Intake open, worker not started: nothing is taken, so the bound is exact.
    batcher.accept()
    futures = [batcher.submit(_obs(1), SPEC).future for _ in range(3)]
    with pytest.raises(Overloaded, match="queue is full") as refused:
        batcher.submit(_obs(1), SPEC)
    assert refused.value.headers == {"Retry-After": "1"}
    batcher.start()
    assert batcher.stop(timeout_s=30)
    assert all(f.done() and f.result().result.actions.shape == (1, 2) for f in futures)
    with pytest.raises(Overloaded, match="shutting down"):
        batcher.submit(_obs(1), SPEC)


def test_a_failing_sampler_call_answers_every_job_with_the_error(sampler):
    batcher = Batcher(sampler, max_batch=8, max_delay_s=0.05, queue_limit=10)
    batcher.start()
    try:
        # Rows of the wrong width reach the sampler only past the request edge's checks: it raises for the call.
        futures = [batcher.submit(np.zeros((1, 5), dtype=np.float32), SPEC).future for _ in range(3)]
        for f in futures:
            with pytest.raises(ValueError, match="shape"):
                f.result(timeout=120)
        # The worker survives and keeps serving.
        assert batcher.submit(_obs(1), SPEC).future.result(timeout=120).result.actions.shape == (1, 2)
    finally:
        batcher.stop()


def test_a_lone_client_is_not_made_to_wait_the_batching_window(sampler):
    # A window far longer than any sampler call: a request made to wait it would time out below.
    window = 120.0
    batcher = Batcher(sampler, max_batch=64, max_delay_s=window, queue_limit=10)
    batcher.start()
    try:
        for _ in range(3):  # one request at a time, as a single closed-loop client sends them
            out = batcher.submit(_obs(1), SPEC).future.result(timeout=window / 2)
            assert out.queue_s < window, f"a lone request waited {out.queue_s:.3f} s"
    finally:
        batcher.stop()


def test_a_deadline_job_waits_a_fraction_of_its_time_left_for_company_and_no_longer_than_max_batch(sampler):
    # No fixed window at all; a job with a deadline a minute away may wait up to half of it for company.
    batcher = Batcher(sampler, max_batch=2, max_delay_s=0.0, queue_limit=10, deadline_window=0.5)
    batcher.accept()
    warm = [
        batcher.submit(_obs(1), SPEC, seed=i).future for i in range(2)
    ]  # one merged call: company is expected
    batcher.start()
    try:
        assert [f.result(timeout=120).batch_rows for f in warm] == [2, 2]
        first = batcher.submit(_obs(1), SPEC, seed=3, deadline=time.monotonic() + 60).future
        time.sleep(0.2)  # far past max_delay_s
        second = batcher.submit(_obs(1), SPEC, seed=4, deadline=time.monotonic() + 60).future
        # Both in one call, answered once max_batch rows were there (not after the 30 s the window allows).
        outs = [f.result(timeout=25) for f in (first, second)]
    finally:
        batcher.stop()
    assert [o.batch_rows for o in outs] == [2, 2]
    assert outs[0].queue_s > outs[1].queue_s


# ----------------------------------------------------------------------------- deadlines, abandon, drain

# Much longer than the reaper's reaction on any machine: 1 row x 4096 chains x 1001 steps of the tiny net.
LONG = SamplerSpec(steps=1000, num_samples=4096)


def test_a_deadline_passing_in_the_queue_is_answered_504_while_the_call_ahead_still_runs(sampler):
    from service.batcher import ClientGone, DeadlineExceeded

    batcher = Batcher(
        sampler, max_batch=8, max_delay_s=0.0, queue_limit=10, metrics=ServiceMetrics().version("m", 1)
    )
    batcher.start()
    try:
        long = batcher.submit(_obs(8), LONG, seed=0)  # 8 x 4096 chains x 1001 steps
        short = batcher.submit(_obs(1), SPEC, seed=1, deadline=time.monotonic() + 0.02)
        with pytest.raises(DeadlineExceeded, match="deadline"):
            short.future.result(timeout=120)
        assert not long.future.done(), "the call ahead should still be running"
        # Its caller gives up: the call stops between steps and the worker is free for the next job.
        batcher.abandon(long)
        with pytest.raises(ClientGone):
            long.future.result(timeout=120)
        assert batcher.submit(_obs(1), SPEC).future.result(timeout=120).result.actions.shape == (1, 2)
    finally:
        batcher.stop()
    text = batcher.metrics.render().decode()
    assert 'irvs_dropped_total{model="m",reason="deadline",version="1"} 1.0' in text
    assert 'irvs_dropped_total{model="m",reason="client_gone",version="1"} 1.0' in text


def test_the_sampler_stops_between_steps_when_asked(sampler):
    from service.sampler import SamplingStopped, segment_for

    asked = []

    def should_stop() -> bool:
        asked.append(1)
        return len(asked) > 3

    with pytest.raises(SamplingStopped) as stopped:
        sampler.sample_segments(_obs(1), LONG, [segment_for(1, 1.0, 0)], should_stop=should_stop)
    assert stopped.value.steps_done == 3
    # The buffers are intact: the next call serves normally.
    assert sampler.sample(_obs(1), SPEC, seed=0).actions.shape == (1, 2)


def test_the_drain_deadline_answers_every_accepted_job_503_and_counts_it(sampler):
    batcher = Batcher(
        sampler, max_batch=1, max_delay_s=0.0, queue_limit=10, metrics=ServiceMetrics().version("m", 1)
    )
    batcher.start()
    jobs = [batcher.submit(_obs(1), LONG, seed=i) for i in range(4)]
    assert not batcher.stop(timeout_s=0.01)
    for job in jobs:
        with pytest.raises(Overloaded, match="shutting down"):
            job.future.result(timeout=120)
    assert batcher.dropped == 4
    assert 'irvs_dropped_total{model="m",reason="drain",version="1"} 4.0' in batcher.metrics.render().decode()


def test_a_deadline_job_is_admitted_on_its_first_step_and_the_rate_counts_the_steps_run(sampler):
    """The sampler stops a job's chains at its deadline, so admission asks whether its first step fits, not its
    whole work; and the measured rate is of the steps a stopped call ran, not of the steps it was asked."""
    batcher = Batcher(sampler, max_batch=8, max_delay_s=0.0, queue_limit=10)
    batcher.start()
    try:
        # Two steps of the long job's chains (3 of its 1001 evaluations), at the work they stand for.
        short = LONG.replace(steps=2)
        first = batcher.submit(_obs(1), short, work=3e6 / 1001).future.result(timeout=120)
        rate = batcher.rate
        assert rate == pytest.approx(3e6 / 1001 / first.sampler_s)
        # 20 times those 3 evaluations: room for its first step 60 times over, while its 1001 evaluations take
        # ~330 times as long (a stall in the measurement above would have to be 16-fold to reach them).
        deadline = time.monotonic() + 20 * first.sampler_s
        out = batcher.submit(_obs(1), LONG, work=1e6, deadline=deadline).future.result(timeout=120)
        assert 0 < out.result.steps < LONG.steps
        ran = 1e6 * (out.result.steps + 1) / (LONG.steps + 1)
        assert batcher.rate == pytest.approx(0.7 * rate + 0.3 * ran / out.sampler_s)
    finally:
        batcher.stop()


def test_a_call_with_a_deadline_counts_in_the_wait_only_until_that_deadline(sampler):
    batcher = Batcher(sampler, max_batch=8, max_delay_s=0.0, queue_limit=10)
    batcher.start()
    try:
        first = batcher.submit(_obs(1), SPEC, work=1000.0).future.result(timeout=120)
        budget = max(200 * first.sampler_s, 0.5)
        job = batcher.submit(_obs(1), LONG, work=1e6, deadline=time.monotonic() + budget)
        while not job.running and not job.future.done():
            time.sleep(0.001)
        # Its work would be a thousand times the first call's; the sampler stops it at the deadline.
        assert 1e6 / batcher.rate > budget
        assert batcher.estimated_wait_s() <= budget
        job.future.result(timeout=120)
    finally:
        batcher.stop()


def test_a_running_call_is_brought_forward_for_a_deadline_job_admitted_behind_it(sampler):
    """A job whose deadline the call in progress would outlast is not refused while that call has a deadline of
    its own: the call stops its chains early enough for the job, and both are answered."""
    batcher = Batcher(sampler, max_batch=8, max_delay_s=0.0, queue_limit=10)
    batcher.start()
    try:
        first = batcher.submit(_obs(1), SPEC, work=1000.0).future.result(timeout=120)
        budget = max(400 * first.sampler_s, 2.0)
        ahead = batcher.submit(_obs(1), LONG, work=1e6, deadline=time.monotonic() + budget)
        while not ahead.running and not ahead.future.done():
            time.sleep(0.001)
        behind = batcher.submit(_obs(1), SPEC, work=1000.0, deadline=time.monotonic() + budget / 2).future
        out = ahead.future.result(timeout=120)
        assert out.result.steps < LONG.steps
        assert behind.result(timeout=120).result.actions.shape == (1, 2)
    finally:
        batcher.stop()


def test_the_answer_reserve_is_the_slowest_recent_answer_at_most_half_the_time_left(sampler):
    batcher = Batcher(sampler, max_batch=8, max_delay_s=0.0, queue_limit=10)
    batcher.observe_answer(0.02)
    batcher.observe_answer(0.001)  # a faster answer: the spike fades, it does not vanish
    assert 0.019 < batcher.answer_reserve_s < 0.02
    assert batcher._reserve(10.0, 10.1) == batcher.answer_reserve_s
    assert batcher._reserve(10.0, 10.01) == pytest.approx(0.005)  # half of what is left
    assert batcher._reserve(10.0, 9.0) == 0.0


def test_a_deadline_shorter_than_the_estimated_wait_is_refused_at_once(sampler):
    batcher = Batcher(sampler, max_batch=8, max_delay_s=0.0, queue_limit=10)
    batcher.start()
    try:
        assert batcher.estimated_wait_s() == 0.0  # nothing measured yet
        batcher.submit(_obs(1), SPEC, work=1000.0).future.result(timeout=120)
        assert batcher.rate is not None and batcher.rate > 0
        # Nothing queued: what the deadline cannot hold is the request's own first step, and the answer says so.
        with pytest.raises(Overloaded, match="own first Langevin step") as refused:
            batcher.submit(_obs(1), SPEC, work=1000.0, deadline=time.monotonic() + 1e-9)
        assert refused.value.status == 429 and "Retry-After" in refused.value.headers
        assert "queue" not in str(refused.value)
        # Behind a long call, the queue's wait is what exceeds it.
        step_s = 1000.0 / batcher.rate
        long = batcher.submit(_obs(1), LONG, work=1000.0 * (4096 * 1001) / (4 * 6))
        while not long.running and not long.future.done():
            time.sleep(0.001)
        with pytest.raises(Overloaded, match="the queue's estimated wait") as refused:
            batcher.submit(_obs(1), SPEC, work=1000.0, deadline=time.monotonic() + 20 * step_s + 0.05)
        batcher.abandon(long)
        # Without a deadline the same job is taken.
        assert batcher.submit(_obs(1), SPEC, work=1000.0).future.result(timeout=120).result.actions.shape == (
            1,
            2,
        )
    finally:
        batcher.stop()
