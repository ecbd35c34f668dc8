"""The robots of `python -m bench.fleet`, one group per process: each robot a `FixedRateController` ticking at the
fleet's rate with the action deadline equal to its period.

    python -m bench.fleet_group GROUP.json RESULT.json

A group is either replay robots (observations replayed from a dataset's episodes in order: no physics in this
process) or live robots (a MuJoCo environment stepped by the action each tick applies). The process prints
`ready` once its policies are built and warmed up, reads one line from stdin (the wall-clock start time), ticks
from then on and writes RESULT.json: per robot its controller's counts, every answer's latency and Langevin
steps, and this process's CPU seconds over the measured window (plus the service's, when its pid is given).

Robot i of a fleet of N starts i/N of a period after the start: phases spread evenly, as robots that were not
switched on together are. A robot names its own warm-start session per episode (`sessions`).
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from bench.common import context_switches, cpu_seconds
from clients.controller import ControllerConfig, ControllerStats, FixedRateController
from clients.errors import PolicyError
from clients.http import HttpPolicy
from clients.local import LocalPolicy
from clients.policy import ActResult, Policy
from clients.rollout import request_seed
from clients.zenoh_policy import ZenohPolicy
from service.protocol.zenoh_config import zenoh_config

# Kinds of policy a robot asks: the service over HTTP or Zenoh, or a sampler in the robot's own process.
KINDS = ("http", "zenoh-stream", "zenoh-query", "ort", "torch")


@dataclass(frozen=True)
class LiveSpec:
    # Environment id and keyword arguments (the model card's), and the card's observation key order.
    env_id: str
    env_kwargs: dict[str, Any]
    obs_keys: list[str] | None
    # Env seeds of the episodes; robot j of the group takes seeds j, j + robots, ...
    seeds: list[int]


@dataclass(frozen=True)
class GroupSpec:
    kind: str
    # Fleet indices of this group's robots (phase, replay episode and session ids follow from them).
    robots: list[int]
    # Robots in the whole fleet (all groups), for the phase spread.
    fleet_size: int
    rate_hz: float
    # Measured seconds per robot (replay robots; live robots run their episodes), after `warmup_s`.
    duration_s: float
    warmup_s: float
    # Per-request sampler settings (steps, num_samples, deadline_ms, ...): None values are the model's defaults.
    settings: dict[str, Any]
    # Each robot names a warm-start session per episode.
    sessions: bool
    # An answer that ran fewer Langevin steps than this is a miss (the fallback applies).
    min_steps: int = 1
    # Replay observations: a .npy of [episodes, T, obs_dim].
    obs_path: str | None = None
    live: LiveSpec | None = None
    # Where the service is (http: its URL; zenoh: endpoint and model name) or the model (ort, torch).
    url: str | None = None
    zenoh_connect: str | None = None
    model_name: str | None = None
    model_path: str | None = None
    precision: str = "auto"
    # Torch-eager robots: the net's size and whether its layers carry spectral norm (random weights).
    torch_net: dict[str, Any] | None = None
    # The service process whose CPU time is read over the window (None: none, or not on this machine).
    service_pid: int | None = None
    # The model's action dimension (the controller's fallback actions).
    act_dim: int = 1
    # Stop the whole group once a miss happened and the window has run this long (0: run it all).
    fail_fast_s: float = 0.0
    # Prefix of session ids, unique per run.
    run_id: str = "fleet"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if (self.obs_path is None) == (self.live is None):
            raise ValueError(
                "a group replays observations (obs_path) or runs live episodes (live), one of them"
            )

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz


class TooFewSteps(PolicyError):
    """An answer that ran fewer Langevin steps than the fleet asks of every action: counted as a miss."""


@dataclass
class Meter:
    # Per answer (in time or late): round trip ms and the Langevin steps its sampler call ran (None: unknown).
    latencies_ms: list[float] = field(default_factory=list)
    steps: list[int | None] = field(default_factory=list)
    # Per answer from the service: [queue_ms, sampler_ms, batch_rows] (its `timing`; empty in-process).
    timings: list[list[float]] = field(default_factory=list)
    too_few_steps: int = 0
    # Failed requests by what failed: the service's status (e.g. "429"), else the error's type.
    errors: dict[str, int] = field(default_factory=dict)


class MeteredPolicy:
    """`policy` asked with the robot's current session and seed; every answer's steps and latency recorded, and an
    answer with fewer than `min_steps` Langevin steps refused (`TooFewSteps`, which the controller counts as a
    miss). The robot object gives `request_settings()` for the tick being asked."""

    def __init__(self, policy: Policy, robot: Any, min_steps: int, default_steps: int | None) -> None:
        self.policy = policy
        self.robot = robot
        self.min_steps = min_steps
        self.default_steps = default_steps
        self.meter = Meter()
        self._lock = threading.Lock()

    def infer(self, observations: Any, **settings: Any) -> ActResult:
        try:
            result = self.policy.infer(observations, **settings, **self.robot.request_settings())
        except PolicyError as exc:
            status = getattr(exc, "status", None)
            kind = str(status) if status is not None else type(exc).__name__
            with self._lock:
                self.meter.errors[kind] = self.meter.errors.get(kind, 0) + 1
            raise
        steps = result.timing.get("steps")
        # In-process torch answers do not say; they always run the steps they were asked.
        steps = int(steps) if steps is not None else settings.get("steps") or self.default_steps
        with self._lock:
            self.meter.latencies_ms.append(round(result.latency_ms, 3))
            self.meter.steps.append(steps)
            timing = result.timing
            if "batch_rows" in timing:
                self.meter.timings.append([timing["queue_ms"], timing["sampler_ms"], timing["batch_rows"]])
            if steps is not None and steps < self.min_steps:
                self.meter.too_few_steps += 1
                raise TooFewSteps(f"the answer ran {steps} Langevin steps, fewer than {self.min_steps}")
        return result

    def reset(self) -> None:
        self.policy.reset()

    def restart(self) -> None:
        """Forget what was recorded (the warm-up's answers are not measured)."""
        with self._lock:
            self.meter = Meter()


class ReplayRobot:
    """Observations of a dataset's episodes in order, from episode `index % episodes`; the next episode (and a new
    session) when one ends."""

    def __init__(self, index: int, episodes: np.ndarray, spec: GroupSpec) -> None:
        self.index = index
        self.episodes = episodes
        self.spec = spec
        self.episode = index % len(episodes)
        self.t = 0
        self.count = 0  # episodes begun, for session ids
        self.tick = 0

    def observation(self) -> np.ndarray:
        if self.t >= self.episodes.shape[1]:
            self.episode = (self.episode + 1) % len(self.episodes)
            self.t = 0
            self.count += 1
        obs = self.episodes[self.episode, self.t]
        self.t += 1
        self.tick += 1
        return obs

    def request_settings(self) -> dict[str, Any]:
        out: dict[str, Any] = {"seed": request_seed(self.spec.seed, (self.index, self.tick))}
        if self.spec.sessions:
            out["session"] = f"{self.spec.run_id}/{self.index}/{self.count}"
        return out


def build_policy(spec: GroupSpec, shared: dict[str, Any]) -> Policy:
    """One robot's policy of the group's kind (Zenoh robots share one session of this process: `shared`)."""
    timeout = max(1.0, 4 * spec.period)
    if spec.kind == "http":
        return HttpPolicy(spec.url or "", timeout=timeout, deadline=timeout)
    if spec.kind.startswith("zenoh"):
        if "zenoh" not in shared:
            shared["zenoh"] = zenoh.open(zenoh_config(connect=[spec.zenoh_connect or ""]))
        mode = "stream" if spec.kind == "zenoh-stream" else "query"
        return ZenohPolicy(
            spec.model_name or "", mode=mode, session=shared["zenoh"], timeout=timeout, deadline=timeout
        )
    if spec.kind == "ort":
        return LocalPolicy(spec.model_path or "", threads=1, precision=spec.precision)
    # torch only in the processes of torch robots.
    from bench.fleet_torch import torch_policy

    return torch_policy(spec.torch_net or {})


def warm_up(policy: MeteredPolicy, obs: np.ndarray, spec: GroupSpec) -> int:
    """A few calls before the start, so nothing is loaded or planned during the window (an answer refused as
    too short, or an error, counts for nothing here); the action dimension, the model's."""
    for _ in range(3):
        with contextlib.suppress(PolicyError):
            policy.infer(obs[None], **_settings(spec))
    policy.restart()
    return spec.act_dim


@dataclass
class RobotResult:
    index: int
    stats: dict[str, Any]
    latencies_ms: list[float]
    steps: list[int | None]
    too_few_steps: int
    # Live robots: one record per episode.
    episodes: list[dict[str, Any]] = field(default_factory=list)
    # Per answer from the service: [queue_ms, sampler_ms, batch_rows].
    timings: list[list[float]] = field(default_factory=list)
    # Failed requests by the service's status or the error's type.
    errors: dict[str, int] = field(default_factory=dict)


def make_controller(
    policy: MeteredPolicy,
    spec: GroupSpec,
    act_dim: int,
    get_obs: Callable[[], Any],
    apply: Callable[[np.ndarray], None],
) -> FixedRateController:
    config = ControllerConfig(rate_hz=spec.rate_hz, act_dim=act_dim, deadline_s=spec.period)
    return FixedRateController(policy, get_obs, apply, config, **_settings(spec))


def _run_replay(
    robot: ReplayRobot,
    policy: MeteredPolicy,
    act_dim: int,
    spec: GroupSpec,
    start: float,
    stop: threading.Event,
    controllers: list[FixedRateController],
) -> RobotResult:
    with make_controller(policy, spec, act_dim, robot.observation, lambda action: None) as controller:
        controllers.append(controller)
        sleep_until(start + spec.period * robot.index / spec.fleet_size)
        if spec.warmup_s > 0:
            controller.run(duration_s=spec.warmup_s, stop=stop)
            controller.stats = ControllerStats()
            policy.restart()
        controller.run(duration_s=spec.duration_s, stop=stop)
        stats = controller.stats.summary()
    meter = policy.meter
    return RobotResult(
        robot.index,
        stats,
        meter.latencies_ms,
        meter.steps,
        meter.too_few_steps,
        timings=meter.timings,
        errors=meter.errors,
    )


def _settings(spec: GroupSpec) -> dict[str, Any]:
    return {k: v for k, v in spec.settings.items() if v is not None}


def sleep_until(when: float) -> None:
    delay = when - time.time()
    if delay > 0:
        time.sleep(delay)


def _own_cpu() -> float:
    times = os.times()
    return times.user + times.system


def run_group(
    spec: GroupSpec, count: int, target: Callable[[int, float, threading.Event, list], RobotResult]
) -> tuple[list[RobotResult], dict[str, Any]]:
    """Say ready, take the start time, run `target(j, start, stop, controllers)` for each of `count` robots in a
    thread of its own, and measure this process's (and the service's) CPU seconds over the window: from the end
    of the warm-up to the last robot's end. With `fail_fast_s`, a miss stops every robot once the window has
    run that long (each robot appends its controller to `controllers` for this watch)."""
    start = _ready_and_start()
    stop = threading.Event()
    controllers: list[FixedRateController] = []
    results: list[RobotResult | None] = [None] * count
    crashed: list[dict[str, Any]] = []

    def one(j: int) -> None:
        try:
            results[j] = target(j, start, stop, controllers)
        except Exception as exc:  # a robot that dies fails the trial with its error, not as a missing row
            crashed.append({"robot": j, "error": f"{type(exc).__name__}: {exc}"})
            traceback.print_exc()

    threads = [threading.Thread(target=one, args=(j,), name=f"robot-{j}", daemon=True) for j in range(count)]
    for thread in threads:
        thread.start()
    sleep_until(start + spec.warmup_s)
    begin, own, service = time.time(), _own_cpu(), _service_cpu(spec)
    switches = context_switches(spec.service_pid) if spec.service_pid else None
    stopped_early = False
    while any(thread.is_alive() for thread in threads):
        threads[0].join(0.25) if threads[0].is_alive() else time.sleep(0.25)
        if (
            spec.fail_fast_s > 0
            and not stop.is_set()
            and time.time() - begin >= spec.fail_fast_s
            and any(c.stats.misses for c in list(controllers))
        ):
            stop.set()
            stopped_early = True
    end_service = _service_cpu(spec)
    end_switches = context_switches(spec.service_pid) if spec.service_pid else None
    window = {
        "window_s": time.time() - begin,
        "own_cpu_s": _own_cpu() - own,
        "service_cpu_s": None if service is None or end_service is None else end_service - service,
        "service_switches": None if switches is None or end_switches is None else end_switches - switches,
        "stopped_early": stopped_early,
        "crashed": crashed,
    }
    return [r for r in results if r is not None], window


def _service_cpu(spec: GroupSpec) -> float | None:
    return cpu_seconds(spec.service_pid) if spec.service_pid else None


def _ready_and_start() -> float:
    """Say ready, then read the start time (time.time()) the fleet gives every group."""
    print("ready", flush=True)
    line = sys.stdin.readline()
    return float(line) if line.strip() else time.time()


def run_replay_group(spec: GroupSpec) -> tuple[list[RobotResult], dict[str, Any]]:
    episodes = np.load(spec.obs_path or "")
    shared: dict[str, Any] = {}
    robots = [ReplayRobot(i, episodes, spec) for i in spec.robots]
    default_steps = spec.settings.get("steps")
    policies = [MeteredPolicy(build_policy(spec, shared), r, spec.min_steps, default_steps) for r in robots]
    try:
        dims = [warm_up(policy, episodes[0, 0], spec) for policy in policies]

        def target(j: int, start: float, stop: threading.Event, controllers: list) -> RobotResult:
            return _run_replay(robots[j], policies[j], dims[j], spec, start, stop, controllers)

        return run_group(spec, len(robots), target)
    finally:
        close_policies(shared, [p.policy for p in policies])


def close_policies(shared: dict[str, Any], policies: list[Policy]) -> None:
    """Close every client (an open Zenoh session keeps a process alive), then the shared Zenoh session."""
    for policy in policies:
        close = getattr(policy, "close", None)
        if close is not None:
            close()
    if "zenoh" in shared:
        shared["zenoh"].close()
