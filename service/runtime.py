"""The request edge shared by HTTP and Zenoh: checks a request against the served model, hands it to the
batcher and turns the batcher's output into the response schema. Library errors (ValueError) become
`service.errors` here, so both transports answer the same status and message for the same mistake."""

from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import Future

import numpy as np
from pydantic import ValidationError

from service.batcher import Batcher, BatchOutput
from service.errors import BadRequest
from service.metrics import ServiceMetrics
from service.model import ServedModel
from service.protocol.errors import validation_message
from service.protocol.sampler import SamplerSettings, SamplerSpec
from service.protocol.schemas import ActRequest, ActResponse, Timing
from service.sampler import Sampler
from service.settings import ServiceSettings

logger = logging.getLogger(__name__)


class Runtime:
    """Everything one served model needs at request time (built in the app's lifespan)."""

    def __init__(self, model: ServedModel, settings: ServiceSettings) -> None:
        self.model = model
        self.settings = settings
        self.name = settings.served_name
        self.metrics = ServiceMetrics()
        self.sampler = Sampler(model)
        self.defaults = self.sampler.default_spec
        self.batcher = Batcher(
            self.sampler,
            max_batch=settings.max_batch,
            max_delay_s=settings.max_delay_ms / 1000.0,
            queue_limit=settings.queue_limit,
            metrics=self.metrics,
            retry_after_s=settings.retry_after_s,
        )
        self.ready = False

    # ---------------------------------------------------------------------------------------- lifecycle

    def start(self) -> None:
        """Start the worker and make one warm-up call (allocates buffers, lets ORT plan its kernels)."""
        self.batcher.start()
        obs = np.asarray(self.model.card.obs_mean, dtype=np.float32)[None]
        start = time.perf_counter()
        self.batcher.submit(obs, self.defaults, seed=0).result()
        logger.info("warm-up call of %s took %.1f ms", self.name, 1000 * (time.perf_counter() - start))
        self.ready = True

    def stop(self) -> bool:
        """Stop intake and answer what is queued."""
        self.ready = False
        return self.batcher.stop(self.settings.drain_timeout_s)

    # ----------------------------------------------------------------------------------------- requests

    def spec_for(self, overrides: SamplerSettings) -> SamplerSpec:
        try:
            return overrides.apply(self.defaults)
        except ValidationError as exc:
            raise BadRequest(validation_message(list(exc.errors()))) from None

    def observations(self, rows: list[list[float]] | np.ndarray) -> np.ndarray:
        obs = np.asarray(rows, dtype=np.float32)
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

    def submit(self, obs: np.ndarray, overrides: SamplerSettings) -> Future:
        """Check and enqueue; the future resolves to a BatchOutput. Raises BadRequest or Overloaded at once."""
        spec = self.spec_for(overrides)
        return self.batcher.submit(obs, spec, overrides.seed)

    def submit_act(self, request: ActRequest) -> Future:
        return self.submit(self.observations(request.observations), request)

    def act_response(self, out: BatchOutput, request_id: str | None = None) -> ActResponse:
        result = out.result
        return ActResponse(
            actions=result.actions.tolist(),
            returns=None if result.returns is None else result.returns.tolist(),
            energies=None if result.energies is None else result.energies.tolist(),
            model=self.name,
            timing=Timing(
                queue_ms=round(1000 * out.queue_s, 3),
                sampler_ms=round(1000 * out.sampler_s, 3),
                batch_rows=out.batch_rows,
            ),
            id=request_id,
        )

    async def act(self, request: ActRequest) -> ActResponse:
        """The HTTP path: await the batcher without blocking the event loop."""
        out = await asyncio.wrap_future(self.submit_act(request))
        return self.act_response(out, request.id)
