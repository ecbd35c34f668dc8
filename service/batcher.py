"""Dynamic batching: concurrent requests merged into one sampler call.

Producers (HTTP handlers on the event loop, Zenoh callbacks on Zenoh's threads) call `submit`, which never blocks:
it either enqueues the job and returns a `concurrent.futures.Future`, or raises `Overloaded` at once (queue full,
draining, or an estimated wait past the request's deadline). One worker thread takes the first waiting job, gathers
more for up to `max_delay` (for a job with a deadline, up to `deadline_window` of its time left; only when recent
traffic suggests company: a lone client is not made to wait) or until
`max_batch` rows, and runs the sampler once per group of jobs that share sampler settings (the tilt and the seed
may differ within a group: they are per-request). The event loop never runs the sampler, so health probes
answer while it works. Every accepted job's future is completed exactly once, with a result or the exception.

Bounded work and time. Each job carries its `work` (FLOPs for energy models, rows otherwise) and an optional
absolute `deadline` (time.monotonic()). The worker measures its throughput (work per second of sampler call), so
the queue's estimated wait is known (`estimated_wait_s`; readiness goes 503 past a bound). A reaper thread answers
a job whose deadline passes while it waits in the queue (`DeadlineExceeded`, 504; once in a call, the sampler
stops its chains by the call's earliest deadline, less the time answers take to reach their callers, and answers
with the best so far; a job with a deadline is admitted when its first step fits, since its full work is never
owed) and, once a drain deadline is set
(`close_intake(deadline)`), every job still unanswered at that moment (`Overloaded`, 503, counted in `dropped`).
A job whose caller has gone (`abandon`: the HTTP client disconnected) is skipped before it runs; a sampler call
whose jobs are all gone or answered stops between Langevin steps.

Warm starts: a job with a session id starts from the chains its session's last answer kept (`service.sessions`),
looked up when its call starts, and its answer keeps its own best final chains for the next one.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import queue
import threading
import time
from collections import deque
from concurrent.futures import Future, InvalidStateError
from dataclasses import dataclass, field, replace

import numpy as np

from service.errors import Overloaded, ServiceError
from service.metrics import VersionMetrics
from service.protocol.sampler import SamplerSpec
from service.sampler import Sampler, SampleResult, SamplingStopped, Segment, segment_for
from service.sessions import SessionStore
from service.turns import Turns

logger = logging.getLogger(__name__)

# Weight of the newest call in the throughput estimate (exponential moving average).
_RATE_WEIGHT = 0.3
# Per answer, the decay of the slowest-recent answer time (`Batcher.observe_answer`).
_RESERVE_DECAY = 0.99
# An accepted request answered 503 at the drain deadline (a request refused after SIGTERM is told only that the
# service is shutting down): a client, and a count of what the drain dropped, can tell the two apart.
DRAIN_MESSAGE = (
    "the service is shutting down and could not serve this request in time; retry on another replica"
)


class DeadlineExceeded(ServiceError):
    """The request's deadline passed before it could be served (504)."""

    status = 504


def _too_short(others: float, own: float, deadline_s: float) -> str:
    """Why a deadline cannot be met, naming what takes the time: the queue ahead, or the request's own first
    step (then waiting does not help: a longer deadline or less work per step does)."""
    if own >= others:
        return (
            f"this request's own first Langevin step and answer take about {own:.3f} s"
            + (f" (after {others:.3f} s of work queued ahead)" if others > 0.0005 else "")
            + f", more than its deadline ({deadline_s:.3f} s); give a longer deadline_ms or fewer rows or "
            "chains (num_samples)"
        )
    return (
        f"the queue's estimated wait ({others:.3f} s of work ahead, then {own:.3f} s for this request's first "
        f"step) exceeds the request's deadline ({deadline_s:.3f} s); retry later or on another replica"
    )


class DeadlineTooShort(Overloaded):
    """The queue's estimated wait (with this request's own work) exceeds its deadline: refused at once with 429
    and Retry-After (the load is too high for this caller's deadline, not a fault of the server)."""

    status = 429


class ClientGone(ServiceError):
    """The caller went away before its answer (nginx's 499: nobody reads it, the metrics count it)."""

    status = 499


@dataclass
class BatchOutput:
    """One job's share of a sampler call."""

    result: SampleResult
    queue_s: float
    sampler_s: float
    batch_rows: int
    # Rows of the job that started from its session's chains (None: the job named no session).
    warm_rows: int | None = None
    # time.monotonic() when the worker handed the answer over (the start of its way back to the caller).
    finished: float = 0.0
    # The job's observations and sampler settings (what the out-of-distribution flag judges the answer by).
    obs: np.ndarray | None = None
    spec: SamplerSpec | None = None


@dataclass(eq=False)
class Job:
    obs: np.ndarray
    spec: SamplerSpec
    seed: int | None
    # Cost in the batcher's units (FLOPs for energy models, rows for explicit ones).
    work: float = 0.0
    # Absolute time.monotonic() by which the caller needs its answer; None: no deadline.
    deadline: float | None = None
    future: Future = field(default_factory=Future)
    arrived: float = field(default_factory=time.monotonic)
    # Answered (or its caller gone) before the worker got to it: skip it, stop the call between steps.
    gone: bool = False
    # Taken into a sampler call: from then on the sampler honours the deadline (best chains so far).
    running: bool = False
    # Warm-start session id (`service.sessions`).
    session: str | None = None

    @property
    def rows(self) -> int:
        return len(self.obs)

    @property
    def group_key(self) -> SamplerSpec:
        # Everything but the tilt must match to share a call: chains and steps shape the whole block.
        return replace(self.spec, eta_inv=0.0)


_STOP = object()


class Batcher:
    def __init__(
        self,
        sampler: Sampler,
        *,
        max_batch: int,
        max_delay_s: float,
        queue_limit: int,
        deadline_window: float = 0.0,
        metrics: VersionMetrics | None = None,
        retry_after_s: int = 1,
        sessions: SessionStore | None = None,
        turns: Turns | None = None,
        max_queued_s: float | None = None,
    ) -> None:
        if max_batch < 1 or queue_limit < 1 or max_delay_s < 0:
            raise ValueError(
                f"max_batch and queue_limit must be >= 1 and max_delay_s >= 0, got max_batch={max_batch}, "
                f"queue_limit={queue_limit}, max_delay_s={max_delay_s}"
            )
        self.sampler = sampler
        self.max_batch = max_batch
        self.max_delay_s = max_delay_s
        self.deadline_window = deadline_window
        self.queue_limit = queue_limit
        self.metrics = metrics
        self.retry_after_s = retry_after_s
        # Kept chains of client sessions (None: sessions are ignored, every request starts cold).
        self.sessions = sessions
        # The CPU budget shared with other loaded versions' batchers (None: this batcher's calls alone).
        self.turns = turns
        # The most seconds of work (at the measured rate) the queue admits; a job that would take it past is
        # refused with 503 unless the queue is empty (None: no cap).
        self.max_queued_s = max_queued_s
        # Seconds an answer takes from the worker to its caller (the HTTP side measures it: `observe_answer`):
        # a call with a deadline stops its chains this much earlier, so the answer, not the sampler, meets it.
        self.answer_reserve_s = 0.0
        # One extra slot so the stop marker always fits behind a full queue.
        self._queue: queue.Queue = queue.Queue(maxsize=queue_limit + 1)
        self._carry: deque[Job] = deque()
        self._accepting = False
        # One lock for intake, the set of unanswered jobs, the work counters and the reaper's heap.
        self._intake = threading.Lock()
        self._wake = threading.Condition(self._intake)
        self._pending = 0
        self._pending_rows = 0
        self._live: set[Job] = set()
        self._pending_work = 0.0
        # (work, started) of the call in progress.
        self._running: tuple[float, float] | None = None
        # When the call in progress stops its chains (its earliest deadline less the answer reserve; brought
        # forward for a job admitted behind it); None: it has no deadline and runs every step.
        self._due: float | None = None
        self._rate: float | None = None  # work per second of sampler call, measured
        self._deadlines: list[tuple[float, int, Job]] = []
        self._seq = itertools.count()
        self._drain_deadline: float | None = None
        self._reaper_stop = False
        # Accepted jobs answered 503 because the drain deadline came first (the shutdown's true count).
        self.dropped = 0
        self._thread: threading.Thread | None = None
        self._reaper: threading.Thread | None = None
        # Recent traffic, read by the worker only: jobs in the last call, when it finished.
        self._last_jobs = 0
        self._idle_since = float("-inf")

    # ----------------------------------------------------------------------------------------- lifecycle

    def accept(self) -> None:
        """Open intake (start() does this too); jobs submitted before start() wait for the worker."""
        with self._intake:
            self._accepting = True

    def start(self) -> None:
        if self._thread is not None:
            return
        self.accept()
        self._thread = threading.Thread(target=self._run, name="irvs-batcher", daemon=True)
        self._thread.start()
        self._reaper = threading.Thread(target=self._reap, name="irvs-batcher-deadlines", daemon=True)
        self._reaper.start()

    def close_intake(self, deadline: float | None = None) -> None:
        """Refuse new jobs (503); with `deadline` (time.monotonic()), every job still unanswered then is answered
        503 and counted in `dropped`. Queued work keeps being served until then."""
        with self._intake:
            was_running = self._accepting
            self._accepting = False
            if deadline is not None and (self._drain_deadline is None or deadline < self._drain_deadline):
                self._drain_deadline = deadline
            self._wake.notify_all()
        if was_running and self._thread is not None:
            self._queue.put(_STOP)

    def stop(self, timeout_s: float = 30.0) -> bool:
        """Stop intake, answer everything already accepted within `timeout_s` (503 past it), end the worker.
        True if every accepted job was served (none dropped, the worker ended in time)."""
        deadline = time.monotonic() + timeout_s
        self.close_intake(deadline)
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        finished = not self._thread.is_alive()
        # Past the deadline the reaper has answered every job; give it a moment to finish doing so.
        with self._intake:
            self._reaper_stop = True
            self._wake.notify_all()
        if self._reaper is not None:
            self._reaper.join(max(1.0, deadline - time.monotonic() + 1.0))
        leftover = self._expire_all(DRAIN_MESSAGE, "drain")
        if not finished:
            logger.error(
                "the sampler call in progress did not end within the drain deadline (%.1f s)", timeout_s
            )
        if self.dropped:
            logger.error(
                "drain deadline (%.1f s) passed: %d accepted requests were answered 503 instead of served",
                timeout_s,
                self.dropped,
            )
        return finished and self.dropped == 0 and leftover == 0

    @property
    def accepting(self) -> bool:
        return self._accepting

    @property
    def depth(self) -> int:
        """Requests accepted and not yet taken into a sampler call."""
        return self._pending

    @property
    def rate(self) -> float | None:
        """Measured throughput: work units per second of sampler call (None before the first call)."""
        return self._rate

    def estimated_wait_s(self, now: float | None = None) -> float:
        """Seconds a job submitted now would wait: queued work plus what is left of the running call, at the
        measured throughput (0 before anything was measured)."""
        with self._intake:
            return self._estimated_wait_locked(time.monotonic() if now is None else now)

    def observe_answer(self, seconds: float) -> None:
        """One answer's way back to its caller, measured there: the reserve is the slowest recent, decaying
        (a spike counts at once and fades over ~70 answers). One writer (the event loop); a float store."""
        self.answer_reserve_s = max(seconds, _RESERVE_DECAY * self.answer_reserve_s)

    def _reserve(self, now: float, deadline: float) -> float:
        """The answer reserve for a call due at `deadline`, at most half the time left (a stall in the answer
        path must not leave later calls no time to sample)."""
        return min(self.answer_reserve_s, 0.5 * max(deadline - now, 0.0))

    def _estimated_wait_locked(self, now: float) -> float:
        if not self._rate:
            return 0.0
        return self._pending_work / self._rate + self._running_left_locked(now)

    def _running_left_locked(self, now: float, margin: float = 1.0) -> float:
        """Seconds left of the call in progress: its work at the measured rate (times `margin`), or until its
        earliest deadline when that comes first (the sampler stops its chains there)."""
        if self._running is None or not self._rate:
            return 0.0
        work, started = self._running
        left = margin * work / self._rate - (now - started)
        if self._due is not None:
            left = min(left, self._due - now)
        return max(left, 0.0)

    def _admit_deadline_job_locked(self, job: Job) -> tuple[float, float]:
        """Seconds before a job with a deadline could have its first step and answer, in two parts: the wait
        for others (the call in progress, the queue's work when the job cannot join the next call: no room in
        max_batch) and its own (a step and the final selection, the answer reserve). Its full work does not count: the sampler stops its chains at the
        deadline. When the call in progress has a deadline and would end too late for this job, it is brought
        forward so that the two share the time left (its own jobs get fewer steps, still answered in time)."""
        assert self._rate and job.deadline is not None
        now = job.arrived
        # Estimates get room for their error (x1.5); a running call's due time is a bound.
        ahead = (
            1.5 * self._pending_work / self._rate if self._pending_rows + job.rows > self.max_batch else 0.0
        )
        steps = max(job.spec.steps, 0) + 1
        need = 1.5 * min(job.work, 2 * job.work / steps) / self._rate + self._reserve(now, job.deadline)
        wait = self._running_left_locked(now, margin=1.5) + ahead + need
        latest_start = job.deadline - 0.001 - ahead - need
        if now + wait + 0.001 > job.deadline and self._due is not None and latest_start > now:
            # Halfway to the job's latest start: the call in progress and this job share the time left (with
            # the latest start itself, calls behind one another would alternate between long and one step).
            self._due = min(self._due, now + 0.5 * (latest_start - now))
        return self._running_left_locked(now, margin=1.5) + ahead, need

    # ------------------------------------------------------------------------------------------- intake

    def submit(
        self,
        obs: np.ndarray,
        spec: SamplerSpec,
        seed: int | None = None,
        *,
        work: float = 0.0,
        deadline: float | None = None,
        session: str | None = None,
    ) -> Job:
        """Enqueue one request; its `future` resolves to a `BatchOutput` (the job itself is what `abandon` takes).
        Raises Overloaded without waiting."""
        job = Job(obs=obs, spec=spec, seed=seed, work=work, deadline=deadline, session=session)
        with self._intake:
            if not self._accepting:
                self._reject("draining")
                raise Overloaded(
                    "the service is shutting down; retry on another replica", retry_after_s=self.retry_after_s
                )
            if self._pending >= self.queue_limit:
                self._reject("queue_full")
                raise Overloaded(
                    f"the request queue is full ({self.queue_limit} waiting); retry after {self.retry_after_s} s",
                    retry_after_s=self.retry_after_s,
                )
            if self.max_queued_s is not None and self._rate and self._pending:
                queued = self._pending_work / self._rate
                if queued + work / self._rate > self.max_queued_s:
                    self._reject("queued_work")
                    raise Overloaded(
                        f"the queue holds {queued:,.1f} s of work, and this request's {work / self._rate:,.1f} s "
                        f"would take it past {self.max_queued_s:g} s (--max-queued-work-s); retry after "
                        f"{self.retry_after_s} s or on another replica",
                        retry_after_s=self.retry_after_s,
                    )
            if deadline is not None:
                others, own = self._admit_deadline_job_locked(job) if self._rate else (0.0, 0.0)
                # Room for the worker's hand-off (1 ms).
                if job.arrived + others + own + 0.001 > deadline:
                    self._reject("deadline")
                    raise DeadlineTooShort(
                        _too_short(others, own, deadline - job.arrived), retry_after_s=self.retry_after_s
                    )
            self._pending += 1
            self._pending_rows += job.rows
            self._pending_work += work
            self._live.add(job)
            self._queue.put_nowait(job)
            if deadline is not None:
                heapq.heappush(self._deadlines, (deadline, next(self._seq), job))
                # The reaper sleeps until the earliest deadline: only a new earliest one changes that (woken for
                # every request, it took the GIL from the event loop once or twice per request).
                if self._deadlines[0][2] is job:
                    self._wake.notify_all()
        self._set_depth()
        return job

    def abandon(self, job: Job) -> None:
        """The caller has gone: answer the job with `ClientGone` (nobody reads it) so it is never run."""
        if self._finish(job, exception=ClientGone("the client closed the connection before its answer")):
            self._drop("client_gone")

    def _reject(self, reason: str) -> None:
        if self.metrics is not None:
            self.metrics.rejected.labels(reason).inc()

    def _drop(self, reason: str) -> None:
        if self.metrics is not None:
            self.metrics.dropped.labels(reason).inc()

    def _set_depth(self) -> None:
        # Under the lock: a gauge written from several threads must not go back to an older count.
        if self.metrics is not None:
            with self._intake:
                self.metrics.queue_depth.set(self._pending)

    # ------------------------------------------------------------------------------------------ answers

    def _finish(
        self, job: Job, value: BatchOutput | None = None, exception: BaseException | None = None
    ) -> bool:
        """Answer a job once; False if it was already answered."""
        with self._intake:
            if job not in self._live:
                return False
            self._live.discard(job)
            job.gone = True
        _resolve(job.future, value, exception)
        return True

    def _expire_all(self, message: str, reason: str) -> int:
        with self._intake:
            jobs = list(self._live)
        count = 0
        for job in jobs:
            if self._finish(job, exception=Overloaded(message, retry_after_s=self.retry_after_s)):
                count += 1
                self._drop(reason)
        if reason == "drain":
            self.dropped += count
        return count

    def _reap(self) -> None:
        """Answer jobs whose deadline passes while they wait, and everything left at the drain deadline."""
        while True:
            expired: list[Job] = []
            drain_due = False
            with self._intake:
                if self._reaper_stop:
                    return
                now = time.monotonic()
                while self._deadlines and self._deadlines[0][0] <= now:
                    _, _, job = heapq.heappop(self._deadlines)
                    # A running job's deadline is the sampler's to keep (it stops its chains in time).
                    if job in self._live and not job.running:
                        expired.append(job)
                # Nor do deadlines of jobs answered or running wake the reaper: it sleeps until the first that
                # is still waiting in the queue.
                while self._deadlines and (
                    self._deadlines[0][2] not in self._live or self._deadlines[0][2].running
                ):
                    heapq.heappop(self._deadlines)
                drain_due = (
                    self._drain_deadline is not None and now >= self._drain_deadline and bool(self._live)
                )
                if not expired and not drain_due:
                    wake = [self._deadlines[0][0]] if self._deadlines else []
                    if self._drain_deadline is not None and now < self._drain_deadline:
                        wake.append(self._drain_deadline)
                    # Bounded waits: a far deadline must not overflow the platform's timeout.
                    self._wake.wait(min(max(min(wake) - now, 0.001), 60.0) if wake else None)
                    continue
            for job in expired:
                budget = job.deadline - job.arrived if job.deadline is not None else 0.0
                if self._finish(
                    job,
                    exception=DeadlineExceeded(
                        f"the request's deadline ({1000 * budget:.0f} ms) passed before it was served; "
                        "allow more time, ask for less work, or retry"
                    ),
                ):
                    self._drop("deadline")
            if drain_due:
                self._expire_all(DRAIN_MESSAGE, "drain")

    # ------------------------------------------------------------------------------------------- worker

    def _next(self, timeout: float | None) -> object:
        if self._carry:
            return self._carry.popleft()
        if timeout is None:
            return self._queue.get()
        if timeout <= 0:
            return self._queue.get_nowait()
        return self._queue.get(timeout=timeout)

    def _run(self) -> None:
        stopping = False
        while True:
            if stopping and not self._carry and self._queue.empty():
                return
            first = self._next(None if not stopping else 0)
            if first is _STOP:
                stopping = True
                continue
            assert isinstance(first, Job)
            batch, rows = [first], first.rows
            deadline = first.arrived + (self._window(first) if self._expect_company(first) else 0.0)
            while rows < self.max_batch:
                try:
                    nxt = self._next(deadline - time.monotonic())
                except queue.Empty:
                    break
                if nxt is _STOP:
                    stopping = True
                    continue
                assert isinstance(nxt, Job)
                if rows + nxt.rows > self.max_batch:
                    self._carry.appendleft(nxt)
                    break
                batch.append(nxt)
                rows += nxt.rows
            self._last_jobs = len(batch)
            self._serve(batch)

    def _window(self, first: Job) -> float:
        """How long a call's first job waits for company: max_delay, or for a job with a deadline a fraction of
        its time left. Merged, 16 one-row clients with 100 ms deadlines are answered by one call that samples
        for most of the deadline; without the wait, each call held the few that had arrived, was cut short for
        the next arrivals (`_admit_deadline_job_locked`), and every request waited behind several calls with a
        few steps each (docs/benchmarks.md, "Deadline sampling")."""
        if first.deadline is None:
            return self.max_delay_s
        return max(self.max_delay_s, self.deadline_window * (first.deadline - first.arrived))

    def _expect_company(self, first: Job) -> bool:
        """Wait the batching window only when traffic suggests others will join: the last call merged several
        requests, or this one arrived while the worker was busy. A lone client (one request at a time, each
        after the previous answer) is served at once instead of paying the window on every request; a burst
        on an idle service is served as its first request alone plus the rest merged."""
        return self._last_jobs > 1 or first.arrived < self._idle_since

    def _serve(self, batch: list[Job]) -> None:
        with self._intake:
            self._pending -= len(batch)
            self._pending_rows -= sum(job.rows for job in batch)
            self._pending_work = max(self._pending_work - sum(job.work for job in batch), 0.0)
            # Jobs already answered (deadline, drain) or whose caller gave up are skipped; so is a cancelled future.
            live = [job for job in batch if job in self._live and not job.future.cancelled()]
            for job in live:
                job.running = True
            self._running = (sum(job.work for job in live), time.monotonic())
        for job in batch:
            if job.future.cancelled():
                self._finish(
                    job
                )  # answered by its own cancellation: no longer live, so a drain does not wait for it
        self._set_depth()
        groups: dict[SamplerSpec, list[Job]] = {}
        for job in live:
            groups.setdefault(job.group_key, []).append(job)
        try:
            for jobs in groups.values():
                self._serve_group(jobs)
        finally:
            with self._intake:
                self._running = None
                self._due = None

    def _serve_group(self, jobs: list[Job]) -> None:
        if self.turns is None:
            self._serve_turn(jobs)
            return
        with self.turns:
            self._serve_turn(jobs)

    def _serve_turn(self, jobs: list[Job]) -> None:
        start = time.monotonic()

        def should_stop() -> bool:
            # Read without the lock: a stale False costs one more step.
            return all(job.gone for job in jobs)

        try:
            obs = jobs[0].obs if len(jobs) == 1 else np.concatenate([job.obs for job in jobs])
            segments = [self._segment(job) for job in jobs]
            # The sampler stops its chains at the last step that fits the earliest deadline of the call,
            # less the answer reserve; a job admitted behind the call may bring that forward (`_due`).
            deadlines = [job.deadline for job in jobs if job.deadline is not None]
            due = min(deadlines, default=None)
            with self._intake:
                self._due = None if due is None else due - self._reserve(start, due)
            result = self.sampler.sample_segments(
                obs,
                jobs[0].spec,
                segments,
                should_stop=should_stop,
                deadline=None if due is None else (lambda: self._due),
            )
        except SamplingStopped as stopped:
            # Every job of the call was answered (deadline, drain) or abandoned: nothing more to say.
            self._idle_since = time.monotonic()
            logger.info(
                "sampler call for %d requests stopped after %d steps: nobody waits for it",
                len(jobs),
                stopped.steps_done,
            )
            return
        except Exception as exc:  # every accepted request gets an answer, also when the sampler fails
            logger.exception("sampler call failed for %d requests", len(jobs))
            self._idle_since = time.monotonic()
            for job in jobs:
                self._finish(job, exception=exc)
            return
        # Before any answer goes out: a request sent in reply to one of these answers arrives after this mark.
        self._idle_since = time.monotonic()
        elapsed = self._idle_since - start
        rows = len(obs)
        work = sum(job.work for job in jobs)
        if self.sampler.is_energy and jobs[0].spec.steps > 0:
            # A deadline stopped the chains early: the rate is of the steps run (work counts steps + 1 evaluations).
            work *= (result.steps + 1) / (jobs[0].spec.steps + 1)
        if work > 0 and elapsed > 0:
            rate = work / elapsed
            with self._intake:
                self._rate = (
                    rate if self._rate is None else (1 - _RATE_WEIGHT) * self._rate + _RATE_WEIGHT * rate
                )
        if self.metrics is not None:
            self.metrics.batch_rows.observe(rows)
            self.metrics.batch_requests.observe(len(jobs))
            self.metrics.sampler_seconds.observe(elapsed)
        offset = 0
        for i, job in enumerate(jobs):
            part = slice(offset, offset + job.rows)
            offset += job.rows
            share = SampleResult(
                actions=result.actions[part],
                returns=None if result.returns is None else result.returns[part],
                energies=None if result.energies is None else result.energies[part],
                steps=result.steps,
            )
            warm = self._keep(job, result, i)
            out = BatchOutput(
                share, start - job.arrived, elapsed, rows, warm, time.monotonic(), job.obs, job.spec
            )
            self._finish(job, out)

    def _segment(self, job: Job) -> Segment:
        """The job's rows in the sampler call: its seed, and for a session its kept chains and how many to keep."""
        segment = segment_for(job.rows, job.spec.eta_inv, job.seed)
        if self.sessions is None or not self.sampler.is_energy:
            return segment
        return self.sessions.prepare(segment, job.session, job.spec.num_samples, self.sampler.y_dim)

    def _keep(self, job: Job, result: SampleResult, index: int) -> int | None:
        """Store the job's best final chains under its session id; its rows that started warm."""
        if job.session is None:
            return None
        if self.sessions is None or result.kept is None or result.warm_rows is None:
            return 0
        self.sessions.record(job.session, result.kept[index])
        return result.warm_rows[index]


def _resolve(
    future: Future, value: BatchOutput | None = None, exception: BaseException | None = None
) -> None:
    try:
        if exception is not None:
            future.set_exception(exception)
        else:
            future.set_result(value)
    except InvalidStateError:  # already resolved or cancelled by its caller: nothing more to say
        pass
