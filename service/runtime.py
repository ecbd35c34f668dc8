"""The request edge shared by HTTP and Zenoh: checks a request against the served model, hands it to the
batcher and turns the batcher's output into the response schema. Library errors (ValueError) become
`service.errors` here, so both transports answer the same status and message for the same mistake."""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
from pydantic import ValidationError

from service.batcher import Batcher, BatchOutput, ClientGone, Job
from service.cost import CostModel, calibrate
from service.errors import BadRequest
from service.metrics import ServiceMetrics, VersionMetrics
from service.model import ServedModel
from service.protocol.errors import validation_message
from service.protocol.ood import OodRule
from service.protocol.sampler import SamplerSettings, SamplerSpec
from service.protocol.schemas import ActRequest, ActResponse, Timing
from service.sampler import Sampler, SampleResult
from service.sessions import SessionConfig, SessionStore
from service.settings import ServiceSettings
from service.turns import Turns

logger = logging.getLogger(__name__)

_FLOAT32_MAX = float(np.finfo(np.float32).max)
# The longest per-request deadline (one hour): past it a request is better sent without one.
MAX_DEADLINE_MS = 3.6e6


class Runtime:
    """Everything one served model version needs at request time (built by the model repository). `name` and
    `version` default to the settings' served name and 1; `metrics` to a registry of its own; `turns` is the CPU
    budget its sampler calls share with the other loaded versions (None: its own)."""

    def __init__(
        self,
        model: ServedModel,
        settings: ServiceSettings,
        *,
        name: str | None = None,
        version: int = 1,
        metrics: ServiceMetrics | None = None,
        turns: Turns | None = None,
    ) -> None:
        self.model = model
        self.settings = settings
        self.name = name or settings.served_name
        self.version = version
        self.metrics: VersionMetrics = (metrics or ServiceMetrics()).version(self.name, version)
        self.sampler = Sampler(model)
        self.defaults = self.sampler.default_spec
        # Kept chains of client sessions (energy models, --session-mb > 0); without it a session id starts cold.
        self.sessions = (
            SessionStore(
                SessionConfig(
                    max_bytes=int(settings.session_mb * 1024 * 1024),
                    ttl_s=settings.session_ttl_s,
                    keep=settings.session_keep,
                )
            )
            if settings.session_mb > 0 and model.card.is_energy_model
            else None
        )
        self.batcher = Batcher(
            self.sampler,
            max_batch=settings.max_batch,
            max_delay_s=settings.max_delay_ms / 1000.0,
            deadline_window=settings.deadline_window,
            queue_limit=settings.queue_limit,
            metrics=self.metrics,
            retry_after_s=settings.retry_after_s,
            sessions=self.sessions,
            turns=turns,
            max_queued_s=settings.max_queued_work_s,
        )
        self.ready = False
        # FLOPs of one chain for one Langevin step (energy models with a recorded net size), else None.
        self.flops_per_chain_step = (
            self.sampler.flops_per_chain_step() if model.card.is_energy_model else None
        )
        # Seconds a request costs here, measured in start() (energy models with a net size; else work is rows).
        self.cost: CostModel | None = None
        # The out-of-distribution flag (service.protocol.ood; None: both checks off).
        self.ood_rule = OodRule.from_card(model.card, settings.ood_quantile, settings.ood_sigma)
        # Set once by begin_drain (SIGTERM): time.monotonic() by which everything accepted is answered.
        self.drain_deadline: float | None = None

    # ---------------------------------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Measure what a request costs here (energy models: `service.cost`), start the worker and make one
        warm-up call through it (allocates buffers, sets the throughput the queue's wait is judged by)."""
        if self.flops_per_chain_step is not None:
            self.cost = calibrate(self.sampler, self.defaults, self.settings.max_batch)
        self.batcher.start()
        obs = np.asarray(self.model.card.obs_mean, dtype=np.float32)[None]
        start = time.perf_counter()
        # The warm-up does not wait for a turn behind the calls other loaded versions are serving (a new version
        # of a busy model would start a whole call later): one row, and nothing else is queued here yet.
        turns, self.batcher.turns = self.batcher.turns, None
        try:
            # With its work, so the throughput is measured before the first request's deadline is judged.
            self.batcher.submit(obs, self.defaults, seed=0, work=self.work(1, self.defaults)).future.result()
        finally:
            self.batcher.turns = turns
        logger.info(
            "warm-up call of %s version %d took %.1f ms",
            self.name,
            self.version,
            1000 * (time.perf_counter() - start),
        )
        self.ready = True

    def begin_drain(self) -> None:
        """First step of a stop: readiness 503, intake closed, and the one drain deadline set (from now)."""
        self.ready = False
        if self.drain_deadline is None:
            self.drain_deadline = time.monotonic() + self.settings.drain_timeout_s
        self.batcher.close_intake(self.drain_deadline)

    def stop(self) -> bool:
        """Answer what is queued until the drain deadline (503 past it). True if nothing was dropped."""
        self.begin_drain()
        assert self.drain_deadline is not None
        return self.batcher.stop(max(self.drain_deadline - time.monotonic(), 0.0))

    @property
    def draining(self) -> bool:
        return self.drain_deadline is not None

    def readiness(self) -> tuple[bool, str]:
        """(ready, why not): warming up, draining, or busy (estimated queue wait over --max-queue-wait-s)."""
        if self.draining or (self.ready and not self.batcher.accepting):
            return False, "draining"
        if not self.ready:
            return False, "warming up"
        wait = self.batcher.estimated_wait_s()
        self.metrics.estimated_wait.set(wait)
        if wait > self.settings.max_queue_wait_s:
            return (
                False,
                f"busy: estimated queue wait {wait:.1f} s exceeds {self.settings.max_queue_wait_s:g} s",
            )
        return True, "ready"

    # ----------------------------------------------------------------------------------------- requests

    def spec_for(self, overrides: SamplerSettings) -> SamplerSpec:
        try:
            return overrides.apply(self.defaults)
        except ValidationError as exc:
            raise BadRequest(validation_message(list(exc.errors()))) from None

    def observations(self, rows: list[list[float]] | np.ndarray) -> np.ndarray:
        wide = np.asarray(rows, dtype=np.float64)
        if wide.size and np.isfinite(wide).all() and np.abs(wide).max() > _FLOAT32_MAX:
            raise BadRequest(
                f"observations hold a number beyond float32's range (+-{_FLOAT32_MAX:.7g}); the model computes in float32"
            )
        obs = wide.astype(np.float32)
        dim = self.model.card.obs_dim
        if obs.ndim != 2 or obs.shape[1] != dim:
            raise BadRequest(
                f"observations must be [B, {dim}] for model {self.name!r} (obs_dim {dim}), got shape "
                f"{list(obs.shape)}"
                + (
                    f"; flatten dict observations in key order {self.model.card.obs_keys}"
                    if self.model.card.obs_keys
                    else ""
                )
            )
        if len(obs) == 0:
            raise BadRequest("observations is empty; send at least one row")
        if len(obs) > self.settings.max_batch:
            raise BadRequest(
                f"a request may hold at most {self.settings.max_batch} observation rows (max batch), got "
                f"{len(obs)}; split it into several requests"
            )
        if not np.isfinite(obs).all():
            raise BadRequest("observations hold NaN or Inf; send finite numbers only")
        return obs

    def flops(self, rows: int, spec: SamplerSpec) -> float | None:
        """FLOPs of a request (rows x chains x (steps + 1) x FLOPs per chain-step), None without a net size."""
        if self.flops_per_chain_step is None:
            return None
        return rows * spec.num_samples * (spec.steps + 1) * self.flops_per_chain_step

    def work(self, rows: int, spec: SamplerSpec) -> float:
        """The batcher's cost of a request: its seconds alone on this machine (`service.cost`, energy models with
        a known net size), else its rows."""
        flops = self.flops(rows, spec)
        if flops is None or self.cost is None:
            return float(rows)
        return self.cost.seconds(flops, spec.steps + 1)

    def check_budget(self, rows: int, spec: SamplerSpec) -> float:
        """The request's work, or BadRequest when it is over either per-request budget: --max-work-gflop, and
        --max-work-s of its estimated seconds here."""
        flops, work = self.flops(rows, spec), self.work(rows, spec)
        shape = f"{rows} rows x {spec.num_samples} chains x {spec.steps + 1} steps"
        if flops is not None and flops > self.settings.max_work_gflop * 1e9:
            self.metrics.rejected.labels("work").inc()
            raise BadRequest(
                f"this request asks for {flops / 1e9:,.0f} GFLOP of sampling ({shape} x "
                f"{self.flops_per_chain_step / 1e6:.3g} MFLOP per chain-step), over the per-request budget of "
                f"{self.settings.max_work_gflop:,.0f} GFLOP (--max-work-gflop); send fewer rows, chains "
                "(num_samples) or steps"
            )
        if self.cost is not None:
            seconds = work / (self.batcher.rate or 1.0)
            if seconds > self.settings.max_work_s:
                self.metrics.rejected.labels("work").inc()
                raise BadRequest(
                    f"this request would take about {seconds:,.1f} s of sampling on this service ({shape}), over "
                    f"the per-request budget of {self.settings.max_work_s:g} s (--max-work-s); send fewer rows, "
                    "chains (num_samples) or steps"
                )
        return work

    def submit(
        self,
        obs: np.ndarray,
        overrides: SamplerSettings,
        deadline_ms: float | None = None,
        received: float | None = None,
    ) -> Job:
        """Check and enqueue; the job's `future` resolves to a BatchOutput. Raises BadRequest (settings, work
        budget) or Overloaded at once. The deadline counts from `received` (time.monotonic() when the request's
        first bytes were read), else from now."""
        spec = self.spec_for(overrides)
        work = self.check_budget(len(obs), spec)
        if deadline_ms is None:
            deadline_ms = getattr(overrides, "deadline_ms", None)
        deadline = None
        if deadline_ms is not None:
            if not math.isfinite(deadline_ms) or not 0 < deadline_ms <= MAX_DEADLINE_MS:
                raise BadRequest(
                    f"the deadline must be between 0 and {MAX_DEADLINE_MS:.0f} ms (one hour), got {deadline_ms} ms"
                )
            deadline = (time.monotonic() if received is None else received) + deadline_ms / 1000.0
        return self.batcher.submit(
            obs, spec, overrides.seed, work=work, deadline=deadline, session=overrides.session
        )

    def submit_act(self, request: ActRequest, received: float | None = None) -> Job:
        """`submit` for an /act request (HTTP or Zenoh): its observations checked, its settings and deadline."""
        return self.submit(self.observations(request.observations), request, received=received)

    async def wait(
        self, job: Job, receive: Callable[[], Awaitable[dict[str, Any]]] | None = None
    ) -> BatchOutput:
        """The HTTP side of a job: await its answer off the event loop. With the request's ASGI `receive`, a
        client that disconnects first abandons the job (it is dropped before it runs, or its call stops between
        steps once nobody waits for it) and ClientGone is raised."""
        answer = asyncio.wrap_future(job.future)
        if receive is None:
            return await answer
        gone = asyncio.ensure_future(_disconnected(receive))
        try:
            await asyncio.wait({answer, gone}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            gone.cancel()
        if answer.done():
            return answer.result()
        self.batcher.abandon(job)
        answer.cancel()
        raise ClientGone("the client closed the connection before its answer")

    def checked(self, result: SampleResult) -> SampleResult:
        """The result with finite numbers only, never a JSON null: an energy that overflows float32 (observations
        far outside the training data) is reported as float32's largest magnitude (NaN as the largest, the
        worst energy); actions or returns that are not finite are an error."""
        if result.energies is not None and not np.isfinite(result.energies).all():
            top = np.finfo(np.float32).max
            result.energies = np.nan_to_num(result.energies, nan=top, posinf=top, neginf=-top)
        for name, values in (("actions", result.actions), ("returns", result.returns)):
            if values is not None and not np.isfinite(values).all():
                raise BadRequest(
                    f"the model's {name} overflowed float32 for these observations (are they in the units and "
                    f"range of the training data, {self.model.card.dataset_id}?); send observations in range"
                )
        return result

    def ood(self, out: BatchOutput, result: SampleResult) -> list[bool] | None:
        """Per row of the job: out of distribution (None: the flag is off). The energy check counts only for a
        call that ran the card's sampler defaults, every step, from cold chains."""
        if self.ood_rule is None or out.obs is None:
            return None
        at_defaults = (
            out.spec == self.defaults
            and (result.steps is None or result.steps >= self.defaults.steps)
            and not out.warm_rows
        )
        return self.ood_rule.flags(out.obs, result.energies, at_defaults).tolist()

    def act_response(self, out: BatchOutput, request_id: str | None = None) -> ActResponse:
        result = self.checked(out.result)
        return ActResponse(
            actions=result.actions.tolist(),
            returns=None if result.returns is None else result.returns.tolist(),
            energies=None if result.energies is None else result.energies.tolist(),
            ood=self.ood(out, result),
            model=self.name,
            version=self.version,
            timing=Timing(
                queue_ms=round(1000 * out.queue_s, 3),
                sampler_ms=round(1000 * out.sampler_s, 3),
                batch_rows=out.batch_rows,
                steps=result.steps if result.energies is not None else None,
                warm_rows=out.warm_rows,
            ),
            id=request_id,
        )

    def answer_sent(self, finished: float) -> None:
        """A deadline answer has been handed to the socket: its way from the worker (the event loop's turns
        behind the other answers of its call, the response built and sent) is what the batcher stops later
        calls' chains that much before their deadlines for."""
        self.batcher.observe_answer(time.monotonic() - finished)


async def _disconnected(receive: Callable[[], Awaitable[dict[str, Any]]]) -> None:
    """Returns when the ASGI server reports the client gone (the body has been read already)."""
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            return
