"""A fixed-rate control loop for external controllers, with a per-step deadline.

Each tick reads `get_observation()`, asks the policy in a worker thread and waits until the tick's deadline. An
answer in time is applied with `apply_action(a)`; otherwise the fallback is applied (hold the last action, or
zero) and the miss is counted. With `ood_fallback`, an answer that flags its state out of distribution (the
service's `ood`: the chosen action's energy beyond the training data's quantile) is not applied either: the
fallback is, and the tick counts in `ood` as well as `misses`. An answer that arrives after its deadline is dropped, never applied: every applied
action belongs to the tick that asked for it, so actions are never applied out of order. At most
`max_in_flight` requests are outstanding; a tick that finds them all busy misses without asking.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

from clients.errors import PolicyError
from clients.policy import Policy
from service.protocol.observations import flatten_observation

log = logging.getLogger(__name__)

Fallback = Literal["hold", "zero"]


@dataclass(frozen=True)
class ControllerConfig:
    # Loop rate, ticks per second.
    rate_hz: float
    # Action dimension (the zero fallback, and holding before any answer arrived).
    act_dim: int
    # Per-tick deadline for the answer, seconds after the tick starts (default: 90% of the period).
    deadline_s: float | None = None
    # What to apply when the answer misses its deadline: the last applied action, or zeros.
    fallback: Fallback = "hold"
    # Outstanding requests allowed (requests past their deadline keep a slot until they finish).
    max_in_flight: int = 2
    # Key order for dict observations (the model card's obs_keys); None: get_observation gives a flat vector.
    obs_keys: tuple[str, ...] | None = None
    # Apply the fallback instead of an answer flagged out of distribution (needs a service with the flag on).
    ood_fallback: bool = False

    def __post_init__(self) -> None:
        if self.rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz}")
        if self.act_dim < 1:
            raise ValueError(f"act_dim must be >= 1, got {self.act_dim}")
        if self.deadline_s is not None and self.deadline_s <= 0:
            raise ValueError(f"deadline_s must be > 0, got {self.deadline_s}")
        if self.fallback not in ("hold", "zero"):
            raise ValueError(f"fallback must be 'hold' or 'zero', got {self.fallback!r}")
        if self.max_in_flight < 1:
            raise ValueError(f"max_in_flight must be >= 1, got {self.max_in_flight}")

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def deadline(self) -> float:
        return self.deadline_s if self.deadline_s is not None else 0.9 * self.period


@dataclass
class ControllerStats:
    # Ticks run.
    ticks: int = 0
    # Ticks whose answer came in time and was applied.
    applied: int = 0
    # Ticks that applied the fallback (late answer, error, or every request slot busy).
    misses: int = 0
    # Answers that came after their tick's deadline and were dropped.
    late_dropped: int = 0
    # Requests that failed with a policy error.
    errors: int = 0
    # Answers in time that flagged their state out of distribution (the fallback applied with ood_fallback).
    ood: int = 0
    # Ticks that started late because the previous tick overran its period.
    overruns: int = 0
    # Wall time of the loop, seconds, and the achieved tick rate.
    duration_s: float = 0.0
    achieved_hz: float = 0.0
    # Round trips of answered requests (in time or late), milliseconds.
    latencies_ms: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        out = asdict(self)
        lat = out.pop("latencies_ms")
        out["latency_p50_ms"] = float(np.percentile(lat, 50)) if lat else None
        out["latency_p99_ms"] = float(np.percentile(lat, 99)) if lat else None
        return out


@dataclass
class _Answer:
    action: np.ndarray
    finished: float
    latency_ms: float
    ood: bool = False


class FixedRateController:
    """Drive `apply_action(policy(get_observation()))` at `config.rate_hz`; see the module docstring."""

    def __init__(
        self,
        policy: Policy,
        get_observation: Callable[[], Any],
        apply_action: Callable[[np.ndarray], None],
        config: ControllerConfig,
        **infer_settings: Any,
    ) -> None:
        self.policy = policy
        self.get_observation = get_observation
        self.apply_action = apply_action
        self.config = config
        self.infer_settings = infer_settings
        self.stats = ControllerStats()
        self._last = np.zeros(config.act_dim, dtype=np.float32)
        self._in_flight = 0
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(max_workers=config.max_in_flight, thread_name_prefix="irvs-ctl")

    @property
    def held_action(self) -> np.ndarray:
        """The action the hold fallback applies: the last one applied in time (zeros before any)."""
        return self._last.copy()

    def reset(self) -> None:
        """Start a new episode: forget the held action and the policy's state (statistics are kept)."""
        self._last = np.zeros(self.config.act_dim, dtype=np.float32)
        self.policy.reset()

    def _ask(self, obs: np.ndarray, deadline: float) -> _Answer:
        start = time.monotonic()
        try:
            result = self.policy.infer(obs[None], **self.infer_settings)
        finally:
            finished = time.monotonic()
            with self._lock:
                self._in_flight -= 1
        ood = bool(result.ood[0]) if result.ood is not None else False
        answer = _Answer(result.actions[0], finished, (finished - start) * 1e3, ood)
        with self._lock:
            self.stats.latencies_ms.append(answer.latency_ms)
            if finished > deadline:
                self.stats.late_dropped += 1
        return answer

    def _answer_in_time(self, future: Future[_Answer], deadline: float) -> np.ndarray | None:
        try:
            answer = future.result(timeout=max(0.0, deadline - time.monotonic()))
        except FutureTimeout:
            return None
        except PolicyError as exc:
            log.warning("policy error, applying the %s fallback: %s", self.config.fallback, exc)
            self.stats.errors += 1
            return None
        # result() can return a hair after the deadline; the answer's own finish time decides.
        if answer.finished > deadline:
            return None
        if answer.ood:
            self.stats.ood += 1
            if self.config.ood_fallback:
                return None
        return answer.action

    def step(self, tick_start: float | None = None) -> bool:
        """One tick: returns True when the policy's answer was applied, False when the fallback was."""
        tick_start = time.monotonic() if tick_start is None else tick_start
        deadline = tick_start + self.config.deadline
        keys = list(self.config.obs_keys) if self.config.obs_keys else None
        obs = flatten_observation(self.get_observation(), keys)
        action: np.ndarray | None = None
        with self._lock:
            free = self._in_flight < self.config.max_in_flight
            if free:
                self._in_flight += 1
        if free:
            action = self._answer_in_time(self._pool.submit(self._ask, obs, deadline), deadline)
        self.stats.ticks += 1
        in_time = action is not None
        if action is None:
            self.stats.misses += 1
            action = self._last.copy() if self.config.fallback == "hold" else np.zeros_like(self._last)
        else:
            self.stats.applied += 1
            self._last = np.asarray(action, dtype=np.float32)
        self.apply_action(action)
        return in_time

    def run(
        self,
        ticks: int | None = None,
        *,
        duration_s: float | None = None,
        stop: threading.Event | None = None,
    ) -> ControllerStats:
        """Tick at the fixed rate until `ticks` ticks, `duration_s` seconds or `stop` is set (one is needed)."""
        if ticks is None and duration_s is None and stop is None:
            raise ValueError("give ticks, duration_s or a stop event, or the loop would never end")
        period = self.config.period
        start = time.monotonic()
        next_tick = start
        done = 0
        while True:
            if ticks is not None and done >= ticks:
                break
            if duration_s is not None and time.monotonic() - start >= duration_s:
                break
            if stop is not None and stop.is_set():
                break
            self.step(next_tick)
            done += 1
            next_tick += period
            now = time.monotonic()
            if now > next_tick:
                # Overran the period: start the next tick now instead of bursting to catch up.
                self.stats.overruns += 1
                next_tick = now
            else:
                time.sleep(next_tick - now)
        self.stats.duration_s += time.monotonic() - start
        self.stats.achieved_hz = self.stats.ticks / self.stats.duration_s if self.stats.duration_s else 0.0
        return self.stats

    def close(self, wait: bool = True) -> None:
        """Stop the worker threads (waiting for outstanding requests when `wait`)."""
        self._pool.shutdown(wait=wait, cancel_futures=True)

    def __enter__(self) -> FixedRateController:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
