"""What a request costs in seconds on this machine, for the work budget (`--max-work-s`), the queue's estimated
wait and its cap (`--max-queued-work-s`).

A Langevin call costs a fixed overhead per energy evaluation (one ONNX Runtime call for the whole block, the
sampler's numpy around it) plus its FLOPs at the throughput large blocks reach. Both are measured at start-up from
two timed calls on the served model, one row at the card's defaults and a full batch of many chains for one step
(enough chains that they, not the overhead, set its time), so the estimate
is right from the first request: a single FLOP rate measured on a one-row call (the overhead is most of it)
priced a large request at ten times what it took.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from service.protocol.sampler import SamplerSpec
from service.sampler import Sampler

logger = logging.getLogger(__name__)

# The calibration's large block runs at least this long (its chains then dominate the overhead), with at most as
# many chains per row as a request may ask for.
CALIBRATION_S = 0.05
MAX_CHAINS = 4096


@dataclass(frozen=True)
class CostModel:
    # Seconds per energy evaluation whatever the block's size.
    eval_s: float
    # FLOPs per second on large blocks.
    flops_per_s: float

    def seconds(self, flops: float, evaluations: int) -> float:
        return evaluations * self.eval_s + flops / self.flops_per_s


def calibrate(sampler: Sampler, spec: SamplerSpec, rows: int) -> CostModel:
    """Time the sampler on one row at `spec` and on `rows` rows for one step (after an untimed warm-up call) and
    solve for the per-evaluation overhead and the FLOP rate."""
    flops_per_chain_step = sampler.flops_per_chain_step()
    if flops_per_chain_step is None:
        raise ValueError("the card records no net size: a cost in seconds needs the FLOPs of a step")
    obs = np.asarray(sampler.card.obs_mean, dtype=np.float32)[None]
    sampler.sample(obs, spec, seed=0)  # ONNX Runtime plans its kernels on the first call

    def timed(batch: np.ndarray, run: SamplerSpec) -> tuple[float, int, float]:
        best = float("inf")
        for _ in range(2):
            start = time.perf_counter()
            sampler.sample(batch, run, seed=0)
            best = min(best, time.perf_counter() - start)
        evaluations = run.steps + 1
        return best, evaluations, len(batch) * run.num_samples * evaluations * flops_per_chain_step

    t1, e1, w1 = timed(obs, spec)
    # A block large enough that its chains, not the overhead, set its time (chains x4 until it takes
    # CALIBRATION_S, or the most a request may ask for).
    batch, chains = np.repeat(obs, rows, axis=0), spec.num_samples
    while True:
        big = spec.replace(steps=1, num_samples=chains)
        t2, e2, w2 = timed(batch, big)
        if t2 >= CALIBRATION_S or chains >= MAX_CHAINS:
            break
        chains = min(4 * chains, MAX_CHAINS)
    det = e1 * w2 - e2 * w1
    per_flop = max((e1 * t2 - e2 * t1) / det, 0.0) if det > 0 else 0.0
    eval_s = max((t1 - w1 * per_flop) / e1, 0.0)
    if per_flop <= 0.0:  # one row's block as large as the batch's, or noise: the one-row call alone
        eval_s, per_flop = 0.0, t1 / w1
    model = CostModel(eval_s=eval_s, flops_per_s=1.0 / per_flop)
    logger.info(
        "cost model: %.3f ms per evaluation + %.2f GFLOP/s (1 row x %d steps: %.1f ms; %d rows x %d chains x 1 "
        "step: %.1f ms)",
        1000 * model.eval_s,
        model.flops_per_s / 1e9,
        spec.steps,
        1000 * t1,
        rows,
        chains,
        1000 * t2,
    )
    return model
