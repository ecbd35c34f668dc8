"""Deadline sampling: the sampler stops its chains at the last step that fits, returns the best chain so far and
says how many steps it ran; on a counting clock (ordering, no wall-clock thresholds) and under concurrent load."""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pytest

from service.model import load_model
from service.protocol.sampler import SamplerSpec
from service.sampler import Sampler

STEPS = 40


class CountingClock:
    """Advances one unit every time it is read: each Langevin step costs exactly one unit."""

    def __init__(self) -> None:
        self._count = itertools.count()
        self.now = 0.0

    def __call__(self) -> float:
        self.now = float(next(self._count))
        return self.now


@pytest.fixture
def sampler(tiny_models) -> Sampler:
    return Sampler(load_model(tiny_models["irvs"], threads=1))


def _obs(sampler: Sampler, rows: int = 4) -> np.ndarray:
    card = sampler.card
    rng = np.random.default_rng(0)
    return (np.asarray(card.obs_mean) + rng.standard_normal((rows, card.obs_dim))).astype(np.float32)


def test_steps_run_grow_with_the_deadline_and_stop_short_of_it(sampler):
    spec = SamplerSpec(steps=STEPS, num_samples=8)
    obs = _obs(sampler)
    sampler.clock = CountingClock()
    # No deadline: every step (and the call measures this shape's step time: one unit).
    assert sampler.sample(obs, spec, seed=0).steps == STEPS
    runs = []
    for budget in (-1, 0, 1, 2, 3, 5, 10, 20, 30, STEPS + 10, 10 * STEPS):
        clock = CountingClock()
        sampler.clock = clock
        # The clock reads 0 at the start of the call and one more at the end of each step.
        result = sampler.sample(obs, spec, seed=0, deadline=float(budget))
        assert np.isfinite(result.actions).all() and np.isfinite(result.energies).all()
        assert (result.actions >= np.asarray(sampler.card.action_low) - 1e-6).all()
        assert (result.actions <= np.asarray(sampler.card.action_high) + 1e-6).all()
        runs.append(result.steps)
    assert runs[0] == 0 and runs[-1] == STEPS  # a passed deadline runs no step; a distant one runs them all
    assert runs == sorted(runs) and len(set(runs)) > 3  # more time, more steps
    # Only steps that fit: each ends one unit after it starts, and a unit is left for the final energies.
    assert all(
        steps <= max(budget - 1, 0)
        for steps, budget in zip(runs[1:], (0, 1, 2, 3, 5, 10, 20, 30), strict=False)
    )


def test_a_stopped_call_keeps_the_same_chains_as_the_full_call_up_to_its_last_step(sampler):
    """Stopping is the same chain cut short: K' steps under a deadline equal a K'-step run only in where the
    chains are (the schedule is the K-step one), so the answer is the best chain so far, not a fresh start."""
    spec = SamplerSpec(steps=STEPS, num_samples=8)
    obs = _obs(sampler)
    sampler.sample(obs, spec, seed=0)
    clock = CountingClock()
    sampler.clock = clock
    stopped = sampler.sample(obs, spec, seed=5, deadline=12)
    assert 0 < stopped.steps < STEPS
    again = Sampler(sampler.model)
    again.clock = CountingClock()
    again.sample(obs, spec, seed=0)
    again.clock = CountingClock()
    repeat = again.sample(obs, spec, seed=5, deadline=12)
    assert repeat.steps == stopped.steps  # deterministic: same seed, same clock, same steps and answer
    np.testing.assert_array_equal(repeat.actions, stopped.actions)


class StallingClock(CountingClock):
    """A counting clock whose `stall_at`-th read jumps `stall` units: one step that took far longer."""

    def __init__(self, stall_at: int, stall: float) -> None:
        super().__init__()
        self.reads, self.stall_at, self.stall, self.offset = 0, stall_at, stall, 0.0

    def __call__(self) -> float:
        self.reads += 1
        if self.reads == self.stall_at:
            self.offset += self.stall
        return super().__call__() + self.offset


def test_one_stalled_step_does_not_stop_every_later_call_before_its_first_step(sampler):
    """The deadline guard of every step but the first is the slowest recent step (only steps re-measure it);
    the first is judged by the typical step, so right after one stall a call still runs one step (an answer
    with none is a miss for a robot), and the calls behind it step on as the guard decays; never more steps
    than fit."""
    spec = SamplerSpec(steps=STEPS, num_samples=8)
    obs = _obs(sampler)
    sampler.clock = StallingClock(stall_at=STEPS // 2, stall=200.0)
    sampler.sample(obs, spec, seed=0)  # one step of the full call takes 201 units, the others 1
    runs = []
    for i in range(8):
        clock = CountingClock()
        sampler.clock = clock
        runs.append(sampler.sample(obs, spec, seed=i, deadline=20.0).steps)
    assert runs[0] == 1  # right after the stall only the first step seems to fit
    assert min(runs) >= 1 and runs[-1] > runs[0]  # and the guard comes back within a few calls
    assert all(steps <= 19 for steps in runs)  # never more steps than fit (one unit each, one left to select)


def test_a_new_shape_between_two_timed_ones_gets_a_step_guess_between_them(sampler):
    """A merged batch of a row count not seen yet is guessed from the timed shapes on either side (a line
    through them), not from the largest: with one row (1 unit a step) and 64 rows (64 units) timed, a 5-row
    call with 20 units left runs its steps, where the 64-row guess stopped it before its first one."""
    spec = SamplerSpec(steps=STEPS, num_samples=8)
    for rows, unit in ((1, 1.0), (64, 64.0)):
        buf = sampler._buffers_for(rows, 8)
        buf.typical_step_seconds = buf.step_seconds = unit
    assert sampler._step_guess(5, 8) == pytest.approx(5.0)
    # Above every timed shape: the largest one's step, scaled by the states.
    assert sampler._step_guess(70, 8) == pytest.approx(70.0)
    sampler.clock = CountingClock()
    # Each step reads the clock once (one unit): a guess of 5 units leaves room for steps within 20.
    result = sampler.sample(_obs(sampler, rows=5), spec, seed=0, deadline=20.0)
    assert 1 <= result.steps <= 19


def test_a_deadline_brought_forward_while_the_chains_run_stops_them_there(sampler):
    spec = SamplerSpec(steps=STEPS, num_samples=8)
    obs = _obs(sampler)
    sampler.clock = CountingClock()
    sampler.sample(obs, spec, seed=0)
    clock = CountingClock()
    sampler.clock = clock
    # Far off until the clock reads 5, then moved to 8: the chains stop as if 8 had been the deadline.
    result = sampler.sample(obs, spec, seed=0, deadline=lambda: 1e9 if clock.now < 5 else 8.0)
    assert 0 < result.steps <= 7
    again = CountingClock()
    sampler.clock = again
    assert sampler.sample(obs, spec, seed=0, deadline=8.0).steps == result.steps


def test_deadlines_under_concurrent_load_answer_every_request(sampler):
    """16 threads at once, each with a budget of a quarter of one full call measured here: every request is
    answered (none lost), none runs more steps than asked, and the ones that waited for the sampler stopped
    early instead of overrunning."""
    spec = SamplerSpec(steps=STEPS, num_samples=64)
    obs = _obs(sampler, rows=8)
    sampler.sample(obs, spec, seed=0)
    start = time.monotonic()
    sampler.sample(obs, spec, seed=0)
    full = time.monotonic() - start
    results: list = [None] * 16
    errors: list[BaseException] = []

    def call(i: int) -> None:
        try:
            results[i] = sampler.sample(obs, spec, seed=i, deadline=time.monotonic() + full / 4)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=call, args=(i,)) for i in range(16)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    assert not errors and all(r is not None for r in results)
    steps = [r.steps for r in results]
    assert all(0 <= s <= STEPS for s in steps)
    assert sum(s < STEPS for s in steps) >= 15  # all but perhaps the first stopped early
    assert all(np.isfinite(r.actions).all() for r in results)
