"""Dynamic batching: concurrent requests merged into one sampler call.

Producers (HTTP handlers on the event loop, Zenoh callbacks on Zenoh's threads) call `submit`, which never blocks:
it either enqueues the job and returns a `concurrent.futures.Future`, or raises `Overloaded` at once (queue full
or draining). One worker thread takes the first waiting job, gathers more for up to `max_delay` (when recent
traffic suggests company; a lone client is not made to wait) or until `max_batch` rows, and runs the sampler once per group of jobs that share sampler settings (the tilt and the seed
may differ within a group: they are per-request). The event loop never runs the sampler, so health probes
answer while it works. Every accepted job's future is completed exactly once, with a result or the exception.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from concurrent.futures import Future, InvalidStateError
from dataclasses import dataclass, field, replace

import numpy as np

from service.errors import Overloaded
from service.metrics import ServiceMetrics
from service.protocol.sampler import SamplerSpec
from service.sampler import Sampler, SampleResult, segment_for

logger = logging.getLogger(__name__)


@dataclass
class BatchOutput:
    """One job's share of a sampler call."""

    result: SampleResult
    queue_s: float
    sampler_s: float
    batch_rows: int


@dataclass
class Job:
    obs: np.ndarray
    spec: SamplerSpec
    seed: int | None
    future: Future = field(default_factory=Future)
    arrived: float = field(default_factory=time.perf_counter)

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
        metrics: ServiceMetrics | None = None,
        retry_after_s: int = 1,
    ) -> None:
        if max_batch < 1 or queue_limit < 1 or max_delay_s < 0:
            raise ValueError(
                f"max_batch and queue_limit must be >= 1 and max_delay_s >= 0, got max_batch={max_batch}, "
                f"queue_limit={queue_limit}, max_delay_s={max_delay_s}"
            )
        self.sampler = sampler
        self.max_batch = max_batch
        self.max_delay_s = max_delay_s
        self.queue_limit = queue_limit
        self.metrics = metrics
        self.retry_after_s = retry_after_s
        # One extra slot so the stop marker always fits behind a full queue.
        self._queue: queue.Queue = queue.Queue(maxsize=queue_limit + 1)
        self._carry: deque[Job] = deque()
        self._accepting = False
        self._intake = threading.Lock()
        self._pending = 0
        self._thread: threading.Thread | None = None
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

    def stop(self, timeout_s: float = 30.0) -> bool:
        """Stop intake, answer everything already accepted, end the worker. True if it drained in time."""
        with self._intake:
            was_running = self._accepting
            self._accepting = False
        if self._thread is None:
            return True
        if was_running:
            self._queue.put(_STOP)
        self._thread.join(timeout_s)
        drained = not self._thread.is_alive()
        if not drained:
            logger.error(
                "batcher did not drain within %.1f s; %d requests unanswered", timeout_s, self._pending
            )
        return drained

    @property
    def accepting(self) -> bool:
        return self._accepting

    @property
    def depth(self) -> int:
        """Requests accepted and not yet taken into a sampler call."""
        return self._pending

    # ------------------------------------------------------------------------------------------- intake

    def submit(self, obs: np.ndarray, spec: SamplerSpec, seed: int | None = None) -> Future:
        """Enqueue one request; its future resolves to a `BatchOutput`. Raises Overloaded without waiting."""
        job = Job(obs=obs, spec=spec, seed=seed)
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
            self._pending += 1
            self._queue.put_nowait(job)
        self._set_depth()
        return job.future

    def _reject(self, reason: str) -> None:
        if self.metrics is not None:
            self.metrics.rejected.labels(reason).inc()

    def _set_depth(self) -> None:
        if self.metrics is not None:
            self.metrics.queue_depth.set(self._pending)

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
            deadline = first.arrived + (self.max_delay_s if self._expect_company(first) else 0.0)
            while rows < self.max_batch:
                try:
                    nxt = self._next(deadline - time.perf_counter())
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

    def _expect_company(self, first: Job) -> bool:
        """Wait the batching window only when traffic suggests others will join: the last call merged several
        requests, or this one arrived while the worker was busy. A lone client (one request at a time, each
        after the previous answer) is served at once instead of paying the window on every request; a burst
        on an idle service is served as its first request alone plus the rest merged."""
        return self._last_jobs > 1 or first.arrived < self._idle_since

    def _serve(self, batch: list[Job]) -> None:
        with self._intake:
            self._pending -= len(batch)
        self._set_depth()
        # A job whose caller gave up (cancelled future) is dropped here; the rest can no longer be cancelled.
        live = [job for job in batch if job.future.set_running_or_notify_cancel()]
        groups: dict[SamplerSpec, list[Job]] = {}
        for job in live:
            groups.setdefault(job.group_key, []).append(job)
        for jobs in groups.values():
            self._serve_group(jobs)

    def _serve_group(self, jobs: list[Job]) -> None:
        start = time.perf_counter()
        try:
            obs = jobs[0].obs if len(jobs) == 1 else np.concatenate([job.obs for job in jobs])
            segments = [segment_for(job.rows, job.spec.eta_inv, job.seed) for job in jobs]
            result = self.sampler.sample_segments(obs, jobs[0].spec, segments)
        except Exception as exc:  # every accepted request gets an answer, also when the sampler fails
            logger.exception("sampler call failed for %d requests", len(jobs))
            self._idle_since = time.perf_counter()
            for job in jobs:
                _resolve(job.future, exception=exc)
            return
        # Before any answer goes out: a request sent in reply to one of these answers arrives after this mark.
        self._idle_since = time.perf_counter()
        elapsed = self._idle_since - start
        rows = len(obs)
        if self.metrics is not None:
            self.metrics.batch_rows.observe(rows)
            self.metrics.batch_requests.observe(len(jobs))
            self.metrics.sampler_seconds.observe(elapsed)
        offset = 0
        for job in jobs:
            part = slice(offset, offset + job.rows)
            offset += job.rows
            share = SampleResult(
                actions=result.actions[part],
                returns=None if result.returns is None else result.returns[part],
                energies=None if result.energies is None else result.energies[part],
            )
            _resolve(job.future, BatchOutput(share, start - job.arrived, elapsed, rows))


def _resolve(
    future: Future, value: BatchOutput | None = None, exception: BaseException | None = None
) -> None:
    try:
        if exception is not None:
            future.set_exception(exception)
        else:
            future.set_result(value)
    except InvalidStateError:  # already resolved: nothing more to say
        pass
