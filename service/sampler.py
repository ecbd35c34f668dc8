"""The tilted Langevin sampler in numpy + ONNX Runtime: the service's hot path.

It follows `service.protocol.sampler` exactly (the torch twin is `trainer.langevin`; a test holds them equal under a
fixed noise sequence). Every chain of every state in the batch moves in one ONNX Runtime call per Langevin step:
the graph evaluates E(s, y) and dE/dy for the whole [B, N] block, so the dense layers run as [B*N, width] GEMMs,
which is where the speed is. The element-wise update runs in place on preallocated buffers that ONNX Runtime
reads and writes through an IO binding, so a step allocates nothing.

Randomness is drawn per *segment* (one request's rows) from that request's own generator, in a fixed order
(initial chains, then one noise block per step, then the softmax draw), so the same seed gives the same action
whether the request was served alone or merged with others.

Large blocks are tiled: a block of at least `MIN_TILED_ROWS` chain rows is cut into tiles of about `TILE_ROWS`
rows (whole states, or chain ranges of one state) that a one-thread session evaluates, concurrently when the
sampler has more than one thread, one tile per core. A tile's activations stay in that core's cache through the
layers, and the cores never wait on each other inside a GEMM: on the paper's 512x8 net, 64x64 ran 1.21x and
16x64 1.06x faster than one call on a two-thread session, 1.17x / 1.07x on one thread (`python -m bench.tiles`).
Small blocks (a single robot's request) stay one multi-threaded call, which is faster there. Tiles change where
the arithmetic runs, not the arithmetic: a test holds the results equal to one call's.

On a GPU (`--device cuda`: the model has a `step_engine`) the chains stay in device memory and each step is one
call of a step graph that also applies the update (`service.device_steps`); the draws, the order and the selection
are the same, and only the noise crosses to the device per step.

Explicit models (bc, rvs, rvs-target) take their forward path: one call, no chains.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass, field

import numpy as np

from service.backends import Engine, Runner
from service.device_steps import DeviceChains
from service.model import ServedModel
from service.protocol.card import ModelCard
from service.protocol.sampler import SamplerSpec

logger = logging.getLogger(__name__)

# Buffer sets kept per (B, N) shape; batch shapes repeat, so a handful covers steady traffic.
_MAX_CACHED_SHAPES = 8
# Chain rows per tile: ~256 rows are meant to keep a 512-wide net's activations (256 x 512 float32 = 512 KiB a
# layer) in a core's L2. No benchmark varies it: `bench.tiles` compares tiles of this size with one call.
TILE_ROWS = 256
# Smaller blocks run as one multi-threaded call: at 1x64 two 32-row tiles ran 0.79x as fast, and from 256 to 512
# rows tiles gained 2-7% at most (the paper's 512x8 net, 2 cores: `python -m bench.tiles --min-rows 64 ...`).
MIN_TILED_ROWS = 1024

# A reduced precision (bf16, int8) moves the chains; the final energies, which select the chain, are fp32's. bf16's
# energy error picks a slightly worse chain among near-equal ones: on the didactic model the chosen action moved
# 5.3% of the box from fp32's (p90 over dataset states, same chains and noise) with bf16 selection, 1.8% with fp32
# selection, less than two fp32 runs with different noise differ (2.6%). Running the last steps in fp32 as well
# changed nothing measurable (1.9% with the last 10% of steps) at 3 fp32 calls in 21 (K = 20), so they do not.
# Observations further than this many standard deviations from the training data's mean are held at that distance
# (see Sampler.__init__): 1e12 keeps the activations of the paper's 512x8 net far below float32's range.
OBS_STD_LIMIT = 1e12
# A deadline leaves room for the final energies and the selection: this many steps' worth.
_FINAL_COST = 1.0

Tile = tuple[slice, slice]  # (states, chains) of the [B, N] block


def plan_tiles(batch: int, chains: int, workers: int, target: int = TILE_ROWS) -> list[Tile]:
    """Cut a [batch, chains] block into tiles of about `target` rows, at least `workers` of them when the block
    allows; each tile is whole states or a chain range of one state, so its arrays are contiguous views."""
    if batch == 1 or chains >= 2 * target:
        # Chain ranges within each state.
        parts = max(round(chains / target), 1)
        if batch * parts < workers:
            parts = min(chains, math.ceil(workers / batch))
        edges = np.linspace(0, chains, parts + 1).round().astype(int)
        return [
            (slice(b, b + 1), slice(int(c0), int(c1)))
            for b in range(batch)
            for c0, c1 in zip(edges[:-1], edges[1:], strict=True)
        ]
    # Groups of whole states, as even as the state count allows.
    count = min(batch, max(workers, round(batch * chains / target)))
    edges = np.linspace(0, batch, count + 1).round().astype(int)
    return [(slice(int(b0), int(b1)), slice(0, chains)) for b0, b1 in zip(edges[:-1], edges[1:], strict=True)]


class SamplingStopped(Exception):
    """`should_stop` said yes between two Langevin steps: nobody waits for this call's result any more."""

    def __init__(self, steps_done: int) -> None:
        super().__init__(f"sampling stopped after {steps_done} steps")
        self.steps_done = steps_done


@dataclass
class SampleResult:
    # Raw-unit actions [B, act_dim], clipped to the card's action bounds.
    actions: np.ndarray
    # Raw-unit predicted returns [B] (return-aware models), clipped to the card's return range; else None.
    returns: np.ndarray | None
    # Untilted energy of the selected chain [B] (energy models); else None.
    energies: np.ndarray | None
    # Langevin steps run: the spec's steps, fewer when a deadline stopped the chains early (0 for explicit models).
    steps: int = 0
    # Per segment: its best `Segment.keep` final chains [rows, keep, D] (normalised, lowest tilted energy first),
    # None where it asked for none; None for explicit models.
    kept: list[np.ndarray | None] | None = None
    # Per segment: its rows that started from warm chains (all or none).
    warm_rows: list[int] | None = None


@dataclass
class Segment:
    """Consecutive rows of a batch that belong to one request: its tilt and its own random generator, and for a
    warm-started request the chains it starts from and how many of its final chains to hand back."""

    rows: int
    eta_inv: float
    rng: np.random.Generator = field(default_factory=np.random.default_rng)
    # [rows, m, D] normalised chains that replace the first m uniform chains of each row (None: all uniform). The
    # uniform draw is made in full all the same, so the generator's sequence does not depend on them.
    warm: np.ndarray | None = None
    # Best final chains to hand back in `SampleResult.kept` (0: none).
    keep: int = 0


def segment_for(rows: int, eta_inv: float, seed: int | None) -> Segment:
    """A segment whose randomness is fixed by `seed` (fresh entropy when None)."""
    return Segment(rows=rows, eta_inv=float(eta_inv), rng=np.random.default_rng(seed))


def _run_all(runners: list[Runner]) -> None:
    for runner in runners:
        runner()


class _Buffers:
    """Preallocated arrays for one (B, N) shape, bound once to the engine's inputs and outputs."""

    def __init__(
        self,
        engine: Engine,
        batch: int,
        chains: int,
        obs_dim: int,
        act_dim: int,
        has_return: bool,
        tiles: tuple[Engine, list[Tile]] | None = None,
        reference: Engine | None = None,
    ) -> None:
        shape = (batch, chains)
        dim = act_dim + int(has_return)
        self.obs = np.zeros((batch, obs_dim), dtype=np.float32)
        self.action = np.zeros((*shape, act_dim), dtype=np.float32)
        self.grad_action = np.zeros((*shape, act_dim), dtype=np.float32)
        self.energy = np.zeros(shape, dtype=np.float32)
        self.u_action = np.zeros((*shape, act_dim), dtype=np.float32)
        self.t_action = np.zeros((*shape, act_dim), dtype=np.float32)
        self.eps = np.zeros((*shape, dim), dtype=np.float32)
        inputs = {"obs": self.obs, "action": self.action}
        outputs = {"energy": self.energy, "grad_action": self.grad_action}
        if has_return:
            self.ret = np.zeros((*shape, 1), dtype=np.float32)
            self.grad_ret = np.zeros((*shape, 1), dtype=np.float32)
            self.u_ret = np.zeros((*shape, 1), dtype=np.float32)
            self.t_ret = np.zeros((*shape, 1), dtype=np.float32)
            self.tilt = np.zeros((batch, 1, 1), dtype=np.float32)
            inputs["ret"] = self.ret
            outputs["grad_ret"] = self.grad_ret
        # The engine reads and writes these arrays in place (no copies per step).
        self.run: Runner = engine.bind(inputs, outputs)
        # Seconds of one Langevin step at this shape (slowest recent), for deadlines; 0 until measured.
        self.step_seconds = 0.0
        # Their running mean: where the slowest-recent guard goes back to when it stops a call before any step.
        self.typical_step_seconds = 0.0
        # Chains in device memory (a model served on a GPU): the step graph's buffers for this shape.
        self.device: DeviceChains | None = None
        # The fp32 engine over the same arrays, for the selecting energies of a reduced precision.
        self.run_reference: Runner | None = reference.bind(inputs, outputs) if reference is not None else None
        # One runner per tile, over views of the same arrays (obs rows of the tile's states).
        self.tile_runners: list[Runner] = []
        if tiles is not None:
            tile_engine, plan = tiles
            for states, chain_range in plan:
                view = {name: arr[states, chain_range] for name, arr in inputs.items() if name != "obs"}
                view["obs"] = self.obs[states]
                out = {name: arr[states, chain_range] for name, arr in outputs.items()}
                self.tile_runners.append(tile_engine.bind(view, out))


class Sampler:
    """Serves one loaded model: `sample(obs, spec)` for a single request, `sample_segments` for a merged batch."""

    def __init__(
        self,
        model: ServedModel,
        *,
        min_tiled_rows: int | None = MIN_TILED_ROWS,
        fp32_selection: bool = True,
    ) -> None:
        """Blocks of at least `min_tiled_rows` chain rows are tiled; None runs every block as one call (for
        comparisons and for tuning the threshold on another CPU: `python -m bench.tiles`). A model served at a
        reduced precision selects its chains on fp32 energies unless `fp32_selection` is False."""
        self.model = model
        self.fp32_selection = fp32_selection
        # The clock deadlines are read on (tests pass a counting one).
        self.clock: Callable[[], float] = time.monotonic
        self.min_tiled_rows = min_tiled_rows
        self.card: ModelCard = model.card
        self.norm = model.card.normalization
        self.obs_dim = model.card.obs_dim
        self.act_dim = model.card.act_dim
        self.is_energy = model.card.is_energy_model
        # The return coordinate exists in the chains only for IRvS; RvS predicts it explicitly.
        self.chain_has_return = model.card.algorithm == "irvs"
        self.y_dim = self.act_dim + int(self.chain_has_return)
        self._buffers: OrderedDict[tuple[int, int], _Buffers] = OrderedDict()
        self._lock = threading.Lock()
        self._action_low = np.asarray(self.card.action_low, dtype=np.float32)
        self._action_high = np.asarray(self.card.action_high, dtype=np.float32)
        self._explicit_inputs = set(model.inputs)
        # Observations are held within OBS_STD_LIMIT standard deviations of the training data's mean: far beyond
        # it (near float32's largest values) the network's activations overflow and the chains turn NaN; within
        # it every answer is finite, and its energy says how far out the state is (the answer's `ood` flag).
        mean = np.asarray(self.card.obs_mean, dtype=np.float64)
        std = np.asarray(self.card.obs_std, dtype=np.float64)
        finite_max = float(np.finfo(np.float32).max)
        self._obs_low = np.clip(mean - OBS_STD_LIMIT * std, -finite_max, finite_max).astype(np.float32)
        self._obs_high = np.clip(mean + OBS_STD_LIMIT * std, -finite_max, finite_max).astype(np.float32)
        # Tile workers besides the caller (started on the first tiled block): one per further thread.
        self._pool: ThreadPoolExecutor | None = None

    @property
    def default_spec(self) -> SamplerSpec:
        """The card's sampler defaults (the spec's own defaults for explicit models)."""
        return self.card.sampler if self.card.sampler is not None else SamplerSpec()

    def flops_per_chain_step(self) -> float | None:
        """Forward plus input-backward FLOPs of one chain for one step (None when the card has no net size)."""
        if self.card.width is None or self.card.depth is None:
            return None
        width, depth = self.card.width, self.card.depth
        return 2.0 * (2 * width * width * depth + 2 * width * (self.y_dim + 1))

    # ----------------------------------------------------------------------------------------------- public

    def sample(
        self,
        obs: np.ndarray,
        spec: SamplerSpec | None = None,
        *,
        seed: int | None = None,
        init: np.ndarray | None = None,
        noise: np.ndarray | None = None,
        deadline: float | Callable[[], float | None] | None = None,
    ) -> SampleResult:
        """Actions for observations [B, obs_dim] (raw units).

        `init` [B, N, D] and `noise` [K, B, N, D] (D = act_dim, plus 1 for IRvS) replace the generator's draws,
        for parity tests; otherwise both come from `seed`. `deadline`: see `sample_segments`.
        """
        spec = spec or self.default_spec
        obs = self._check_obs(obs)
        return self.sample_segments(
            obs, spec, [segment_for(len(obs), spec.eta_inv, seed)], init=init, noise=noise, deadline=deadline
        )

    def sample_segments(
        self,
        obs: np.ndarray,
        spec: SamplerSpec,
        segments: list[Segment],
        *,
        init: np.ndarray | None = None,
        noise: np.ndarray | None = None,
        should_stop: Callable[[], bool] | None = None,
        deadline: float | Callable[[], float | None] | None = None,
    ) -> SampleResult:
        """One call for a merged batch: `segments` partition the rows of `obs` (in order), each with its own tilt
        and generator. `spec.eta_inv` is ignored in favour of the segments'. `should_stop`, asked between
        Langevin steps, ends the call with `SamplingStopped` (its callers have gone).

        `deadline` (absolute, on the sampler's clock, `time.monotonic()` by default): before each step the
        sampler checks that the step, the final energies and the selection still fit before it, from the times
        of this shape's earlier steps; when they do not, it stops the chains there, selects the best chain so far
        and reports the steps it ran in `SampleResult.steps` (0 when even the first does not fit). A callable
        is read before every step (a caller may bring the deadline forward while the chains run)."""
        obs = self._check_obs(obs)
        if sum(seg.rows for seg in segments) != len(obs):
            raise ValueError(
                f"segments cover {sum(seg.rows for seg in segments)} rows but the batch has {len(obs)}"
            )
        with self._lock:
            if not self.is_energy:
                return self._explicit(obs, segments)
            return self._langevin(obs, spec, segments, init, noise, should_stop, deadline)

    # ---------------------------------------------------------------------------------------------- checks

    def _check_obs(self, obs: np.ndarray) -> np.ndarray:
        arr = np.asarray(obs, dtype=np.float32)
        if arr.ndim != 2 or arr.shape[1] != self.obs_dim:
            raise ValueError(f"observations must have shape [B, {self.obs_dim}], got {list(arr.shape)}")
        if len(arr) == 0:
            raise ValueError("observations must hold at least one row")
        if not np.isfinite(arr).all():
            raise ValueError("observations must be finite (found NaN or Inf)")
        return np.ascontiguousarray(np.clip(arr, self._obs_low, self._obs_high))

    def _buffers_for(self, batch: int, chains: int) -> _Buffers:
        key = (batch, chains)
        buf = self._buffers.get(key)
        if buf is None:
            tiles = None
            limit = self.min_tiled_rows
            if limit is not None and self.model.tile_engine is not None and batch * chains >= limit:
                tiles = (self.model.tile_engine, plan_tiles(batch, chains, self.model.threads))
            assert self.model.engine is not None  # every energy model is loaded with one
            buf = _Buffers(
                self.model.engine,
                batch,
                chains,
                self.obs_dim,
                self.act_dim,
                self.chain_has_return,
                tiles,
                self.model.reference_engine if self.fp32_selection else None,
            )
            if self.model.step_engine is not None:
                buf.device = self.model.step_engine.chains(batch, chains, self.obs_dim, self.act_dim)
            buf.step_seconds = self._step_guess(batch, chains)
            self._buffers[key] = buf
            if len(self._buffers) > _MAX_CACHED_SHAPES:
                self._buffers.popitem(last=False)
        else:
            self._buffers.move_to_end(key)
        return buf

    def _step_guess(self, batch: int, chains: int) -> float:
        """A new shape's step time before it is measured, from the typical steps of cached shapes with as many
        chains: between the nearest timed shapes with fewer and with more states, the line through the two (a
        step's time is a per-call part plus a per-state part); with only larger ones, the nearest of them (an
        upper bound); with only smaller ones, the largest scaled by the states. Merged batches take every row
        count up to --max-batch, so a deadline call often meets a shape it has not timed, and without a guess
        it would run its first step blind. The cost model times one state and --max-batch states at start-up,
        so the nearest larger shape is often --max-batch's: taking its step time for a 5-state call stopped such
        calls before their first step (a miss for every robot in the call) with most of their time left."""
        timed = [
            (b, buf.typical_step_seconds)
            for (b, n), buf in self._buffers.items()
            if n == chains and buf.typical_step_seconds
        ]
        above = [(b, t) for b, t in timed if b >= batch]
        below = [(b, t) for b, t in timed if b < batch]
        if above and below:
            (b0, t0), (b1, t1) = max(below), min(above)
            return t0 + (t1 - t0) * (batch - b0) / (b1 - b0)
        if above:
            return min(above)[1]
        if below:
            b, t = max(below)
            return t * batch / b
        return 0.0

    # ------------------------------------------------------------------------------------------ explicit

    def _explicit(self, obs: np.ndarray, segments: list[Segment]) -> SampleResult:
        session = self.model.session
        if "eta_inv" not in self._explicit_inputs:
            outputs = dict(zip(self.model.outputs, session.run(None, {"obs": obs}), strict=True))
        else:
            # RvS takes one tilt per call: run each distinct tilt once over its rows.
            outputs = {}
            starts = np.cumsum([0] + [seg.rows for seg in segments])
            for eta in sorted({seg.eta_inv for seg in segments}):
                rows = np.concatenate(
                    [np.arange(starts[i], starts[i + 1]) for i, s in enumerate(segments) if s.eta_inv == eta]
                )
                feed = {"obs": obs[rows], "eta_inv": np.array([eta], dtype=np.float32)}
                for name, value in zip(self.model.outputs, session.run(None, feed), strict=True):
                    if name not in outputs:
                        outputs[name] = np.zeros((len(obs), *value.shape[1:]), dtype=value.dtype)
                    outputs[name][rows] = value
        actions = self._raw_actions(outputs["action"])
        returns = self._raw_returns(outputs["ret"]) if "ret" in outputs else None
        return SampleResult(actions=actions, returns=returns, energies=None)

    # ------------------------------------------------------------------------------------------ langevin

    def _langevin(
        self,
        obs: np.ndarray,
        spec: SamplerSpec,
        segments: list[Segment],
        init: np.ndarray | None,
        noise: np.ndarray | None,
        should_stop: Callable[[], bool] | None = None,
        deadline: float | Callable[[], float | None] | None = None,
    ) -> SampleResult:
        batch, chains, dim = len(obs), spec.num_samples, self.y_dim
        due: Callable[[], float | None] = deadline if callable(deadline) else (lambda: deadline)
        sizes = spec.step_sizes()
        if init is not None and init.shape != (batch, chains, dim):
            raise ValueError(f"init must have shape {(batch, chains, dim)}, got {tuple(init.shape)}")
        if noise is not None and noise.shape != (len(sizes), batch, chains, dim):
            raise ValueError(
                f"noise must have shape {(len(sizes), batch, chains, dim)}, got {tuple(noise.shape)}"
            )
        buf = self._buffers_for(batch, chains)
        bounds = [(0, 0)] * len(segments)
        start = 0
        for i, seg in enumerate(segments):
            bounds[i] = (start, start + seg.rows)
            start += seg.rows

        buf.obs[...] = obs
        warm_rows = self._start_chains(buf, spec, segments, bounds, init)
        sigma, clip = np.float32(spec.noise_scale), spec.delta_clip
        device = buf.device
        if device is not None:
            (low, high), (ret_low, ret_high) = spec.box, spec.return_box
            box = {
                "sigma": sigma,
                "clip": clip,
                "low": low,
                "high": high,
                "ret_low": ret_low,
                "ret_high": ret_high,
            }
            ret = (buf.ret, buf.tilt) if self.chain_has_return else (None, None)
            device.load(buf.obs, buf.action, *ret, box)
        clock = self.clock
        steps_run = len(sizes)
        # `sample` weighs the chains at their starts: the tilted energies of the first evaluation.
        start_score: np.ndarray | None = None
        last = clock()
        for k, alpha in enumerate(sizes):
            if should_stop is not None and should_stop():
                raise SamplingStopped(k)
            limit = due()
            # The first step is judged by the typical step time, the later ones by the slowest recent: a call
            # that runs no step answers with chains nobody refined (a miss for a robot, as a late answer is),
            # and after one stall the slowest-recent guard made that the rule for the calls behind it.
            guard = (buf.typical_step_seconds or buf.step_seconds) if k == 0 else buf.step_seconds
            if limit is not None and last + guard * (1 + _FINAL_COST) > limit:
                steps_run = k
                if k == 0:
                    # Only steps re-measure the guard: after one stall, every later call at this shape and
                    # deadline would stop here for good. Halve it toward the typical step instead.
                    buf.step_seconds = max(buf.typical_step_seconds, 0.5 * buf.step_seconds)
                break
            if device is None:
                self._evaluate(buf)
                if k == 0 and spec.select == "sample":
                    start_score = self._tilted(buf)
            if noise is not None:
                eps = noise[k]
            else:
                eps = buf.eps
                for (r0, r1), seg in zip(bounds, segments, strict=True):
                    seg.rng.standard_normal(dtype=np.float32, out=eps[r0:r1])
            alpha32 = np.float32(alpha)
            if device is not None:
                device.step(eps, alpha32)
                if k == 0 and spec.select == "sample":
                    # The first step's energies are the start chains', which the host buffers still hold.
                    buf.energy[...] = device.energies()
                    start_score = self._tilted(buf)
            else:
                self._host_step(buf, eps, sigma, clip, alpha32, spec)
            now = clock()
            # The slowest recent step of this shape, decaying: a stall counts at once, a recovery slowly.
            buf.step_seconds = max(now - last, 0.9 * buf.step_seconds)
            typical = buf.typical_step_seconds
            buf.typical_step_seconds = now - last if typical == 0.0 else 0.9 * typical + 0.1 * (now - last)
            last = now
        # The selecting energies: fp32's when a reduced precision moved the chains; the device's chains come back.
        if device is not None:
            device.finish(buf.action, buf.ret if self.chain_has_return else None, buf.energy)
        else:
            self._evaluate(buf, reference=True)
        result = self._select(buf, segments, bounds, spec.select, start_score)
        result.steps = steps_run
        result.warm_rows = warm_rows
        return result

    def _start_chains(
        self,
        buf: _Buffers,
        spec: SamplerSpec,
        segments: list[Segment],
        bounds: list[tuple[int, int]],
        init: np.ndarray | None,
    ) -> list[int]:
        """The chains' starts (`init`, else uniform in the box, drawn per segment in the torch twin's order:
        low + span * U), each segment's warm chains over its first uniform ones, and the tilt; returns each
        segment's warm rows."""
        chains, dim, act = spec.num_samples, self.y_dim, self.act_dim
        low, high = spec.box
        # The return coordinate starts and stays in the data's [-1, 1] (the spec's return box), not the buffered box.
        ret_low, ret_high = spec.return_box
        if init is not None:
            buf.action[...] = init[..., :act]
            if self.chain_has_return:
                buf.ret[...] = init[..., act:]
        else:
            for (r0, r1), seg in zip(bounds, segments, strict=True):
                draw = seg.rng.random((r1 - r0, chains, dim), dtype=np.float32)
                buf.action[r0:r1] = low + (high - low) * draw[..., :act]
                if self.chain_has_return:
                    buf.ret[r0:r1] = ret_low + (ret_high - ret_low) * draw[..., act:]
        warm_rows = [self._place_warm(buf, r0, seg) for (r0, _), seg in zip(bounds, segments, strict=True)]
        if self.chain_has_return:
            for (r0, r1), seg in zip(bounds, segments, strict=True):
                # d/dG of -eta_inv * G: the tilt sits on the return coordinate only.
                buf.tilt[r0:r1] = -seg.eta_inv if seg.eta_inv else 0.0
        return warm_rows

    def _host_step(
        self,
        buf: _Buffers,
        eps: np.ndarray,
        sigma: np.float32,
        clip: float,
        alpha: np.float32,
        spec: SamplerSpec,
    ) -> None:
        """One Langevin step of the host's chains: u = clip(0.5 * (grad + tilt) + sigma * eps, -c, c);
        y = clip(y - alpha * u, box), actions in the buffered box, the return in the return box. Same op order as
        the torch twin, so float32 results agree to rounding (the step graph on a device, too)."""
        act = self.act_dim
        low, high = spec.box
        self._step(
            buf.action,
            buf.grad_action,
            None,
            eps[..., :act],
            buf.u_action,
            buf.t_action,
            sigma,
            clip,
            alpha,
            low,
            high,
        )
        if self.chain_has_return:
            ret_low, ret_high = spec.return_box
            self._step(
                buf.ret,
                buf.grad_ret,
                buf.tilt,
                eps[..., act:],
                buf.u_ret,
                buf.t_ret,
                sigma,
                clip,
                alpha,
                ret_low,
                ret_high,
            )

    def _place_warm(self, buf: _Buffers, r0: int, seg: Segment) -> int:
        """Put a segment's warm chains over its first uniform ones; the rows that got them."""
        if seg.warm is None:
            return 0
        chains, rows = seg.warm, seg.rows
        if chains.ndim != 3 or chains.shape[0] != rows or chains.shape[2] != self.y_dim:
            raise ValueError(
                f"warm chains must have shape [{rows}, m, {self.y_dim}], got {list(chains.shape)}"
            )
        m = min(chains.shape[1], buf.action.shape[1])
        buf.action[r0 : r0 + rows, :m] = chains[:, :m, : self.act_dim]
        if self.chain_has_return:
            buf.ret[r0 : r0 + rows, :m] = chains[:, :m, self.act_dim :]
        return rows

    def _evaluate(self, buf: _Buffers, reference: bool = False) -> None:
        """Energy and gradients of every chain, into the buffers: one call, or the tiles concurrently."""
        if reference and buf.run_reference is not None:
            buf.run_reference()
            return
        if not buf.tile_runners:
            buf.run()
            return
        workers = self.model.threads
        if self._pool is None and workers > 1:
            self._pool = ThreadPoolExecutor(workers - 1, thread_name_prefix="irvs-tile")
        # Tiles dealt round-robin to the workers; the calling thread takes the first share itself (one hand-off
        # fewer per step, which matters at small blocks). The runtimes release the GIL while they run.
        shares = [buf.tile_runners[i::workers] for i in range(workers)]
        pending = [self._pool.submit(_run_all, share) for share in shares[1:] if share]  # type: ignore[union-attr]
        try:
            _run_all(shares[0])
        finally:
            # No tile may outlive the call, also when one fails: the next call reuses these buffers.
            wait(pending)
        for future in pending:
            future.result()  # re-raises a tile's error

    @staticmethod
    def _step(
        y: np.ndarray,
        grad: np.ndarray,
        tilt: np.ndarray | None,
        eps: np.ndarray,
        u: np.ndarray,
        tmp: np.ndarray,
        sigma: np.float32,
        clip: float,
        alpha: np.float32,
        low: float,
        high: float,
    ) -> None:
        if tilt is not None:
            np.add(grad, tilt, out=u)
            np.multiply(u, np.float32(0.5), out=u)
        else:
            np.multiply(grad, np.float32(0.5), out=u)
        np.multiply(eps, sigma, out=tmp)
        np.add(u, tmp, out=u)
        np.clip(u, -clip, clip, out=u)
        np.multiply(u, alpha, out=tmp)
        np.subtract(y, tmp, out=y)
        np.clip(y, low, high, out=y)

    def _tilted(self, buf: _Buffers) -> np.ndarray:
        """Tilted energy E - eta_inv * G of every chain, as it stands (buf.tilt holds -eta_inv per row)."""
        if self.chain_has_return:
            return buf.energy + buf.tilt[..., 0] * buf.ret[..., 0]
        return buf.energy.copy()

    def _select(
        self,
        buf: _Buffers,
        segments: list[Segment],
        bounds: list[tuple[int, int]],
        rule: str,
        start_score: np.ndarray | None = None,
    ) -> SampleResult:
        """One chain per state by `rule` (see `service.protocol.sampler`); `sample` draws with the weights of
        `start_score`, the tilted energies at the chains' starts (the final ones when no step ran)."""
        energy = buf.energy
        score = self._tilted(buf)
        if rule == "argmin":
            index = np.argmin(score, axis=1)
        elif rule in ("softmax", "sample"):
            if rule == "sample" and start_score is not None:
                score = start_score
            index = np.empty(len(score), dtype=np.int64)
            for (r0, r1), seg in zip(bounds, segments, strict=True):
                logits = -score[r0:r1].astype(np.float64)
                logits -= logits.max(axis=1, keepdims=True)
                probs = np.exp(logits)
                probs /= probs.sum(axis=1, keepdims=True)
                # Inverse-CDF draw: one uniform per state from the segment's generator.
                draws = seg.rng.random(r1 - r0)
                cdf = np.cumsum(probs, axis=1)
                index[r0:r1] = np.minimum((cdf < draws[:, None]).sum(axis=1), probs.shape[1] - 1)
        else:
            raise ValueError(f"select must be 'argmin', 'softmax' or 'sample', got {rule!r}")
        rows = np.arange(len(score))
        actions = self._raw_actions(buf.action[rows, index])
        returns = self._raw_returns(buf.ret[rows, index, 0]) if self.chain_has_return else None
        kept = [
            self._best_chains(buf, score, r0, r1, seg.keep)
            for (r0, r1), seg in zip(bounds, segments, strict=True)
        ]
        return SampleResult(actions=actions, returns=returns, energies=energy[rows, index].copy(), kept=kept)

    def _best_chains(
        self, buf: _Buffers, score: np.ndarray, r0: int, r1: int, keep: int
    ) -> np.ndarray | None:
        """A segment's `keep` final chains of lowest tilted energy per state, best first, as new [rows, keep, D]."""
        if keep <= 0:
            return None
        keep = min(keep, score.shape[1])
        order = np.argsort(score[r0:r1], axis=1, kind="stable")[:, :keep, None]
        parts = [buf.action[r0:r1]] + ([buf.ret[r0:r1]] if self.chain_has_return else [])
        return np.take_along_axis(np.concatenate(parts, axis=2), order, axis=1)

    # ----------------------------------------------------------------------------------------------- units

    def _raw_actions(self, normalised: np.ndarray) -> np.ndarray:
        raw = self.norm.denormalize_action(normalised)
        # Chains may sit in the boundary buffer just outside [-1, 1]; a controller must get in-bounds actions.
        return np.clip(raw, self._action_low, self._action_high)

    def _raw_returns(self, normalised: np.ndarray) -> np.ndarray:
        raw = self.norm.denormalize_return(np.asarray(normalised).reshape(-1))
        low, high = self.norm.return_low, self.norm.return_high
        return np.clip(raw, min(low, high), max(low, high)).astype(np.float32)
