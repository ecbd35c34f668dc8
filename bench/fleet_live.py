"""Live robots of `python -m bench.fleet`: a MuJoCo environment per robot, stepped by the action each tick of its
`FixedRateController` applies (the policy's answer in time, else the held fallback), so task success is measured
at the fleet's operating point with what late actions cost. Runs in a group process of its own
(`bench.fleet_robots`), apart from the replay robots, which spend no CPU on physics."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from bench.fleet_robots import (
    GroupSpec,
    LiveSpec,
    MeteredPolicy,
    RobotResult,
    build_policy,
    close_policies,
    make_controller,
    run_group,
    sleep_until,
    warm_up,
)
from clients.envs import make_env
from clients.rollout import is_success, request_seed
from service.protocol.observations import flatten_observation


class LiveRobot:
    """One environment; `observation()` is the current state, `apply(action)` steps it (once the episode has
    ended, ticks until the loop stops apply nothing)."""

    def __init__(self, index: int, live: LiveSpec, spec: GroupSpec) -> None:
        self.index = index
        self.live = live
        self.spec = spec
        self.env = make_env(live.env_id, **live.env_kwargs)
        space = self.env.action_space
        self.low, self.high = space.low, space.high
        self.episode_seed = 0
        self.step = 0
        self.total = 0.0
        self.info: dict[str, Any] = {}
        self.obs = np.zeros(0, dtype=np.float32)
        self.ended = threading.Event()

    def begin(self, seed: int) -> np.ndarray:
        obs, _ = self.env.reset(seed=seed)
        self.episode_seed, self.step, self.total, self.info = seed, 0, 0.0, {}
        self.obs = flatten_observation(obs, self.live.obs_keys)
        self.ended.clear()
        return self.obs

    def observation(self) -> np.ndarray:
        return self.obs

    def apply(self, action: np.ndarray) -> None:
        if self.ended.is_set():
            return
        obs, reward, terminated, truncated, info = self.env.step(np.clip(action, self.low, self.high))
        self.obs = flatten_observation(obs, self.live.obs_keys)
        self.total += float(reward)
        self.step += 1
        self.info = info
        if terminated or truncated:
            self.ended.set()

    def request_settings(self) -> dict[str, Any]:
        out: dict[str, Any] = {"seed": request_seed(self.spec.seed, (self.episode_seed, self.step))}
        if self.spec.sessions:
            out["session"] = f"{self.spec.run_id}/live/{self.episode_seed}"
        return out


def _episodes(
    robot: LiveRobot,
    policy: MeteredPolicy,
    act_dim: int,
    seeds: list[int],
    spec: GroupSpec,
    controllers: list,
) -> RobotResult:
    records = []
    latencies: list[float] = []
    steps: list[int | None] = []
    too_few = 0
    with make_controller(policy, spec, act_dim, robot.observation, robot.apply) as controller:
        controllers.append(controller)
        for seed in seeds:
            robot.begin(seed)
            controller.reset()
            policy.restart()
            before = dict(controller.stats.summary())
            limit = getattr(robot.env.spec, "max_episode_steps", None) or 1000
            controller.run(ticks=limit + 1, stop=robot.ended)
            after = controller.stats.summary()
            meter = policy.meter
            ran = [s for s in meter.steps if s is not None]
            records.append(
                {
                    "seed": seed,
                    "tasks": robot.total,
                    "success": is_success(robot.info),
                    "env_steps": robot.step,
                    **{k: after[k] - before[k] for k in ("ticks", "misses", "late_dropped", "errors")},
                    "too_few_steps": meter.too_few_steps,
                    "steps_per_action": float(np.mean(ran)) if ran else None,
                }
            )
            latencies += meter.latencies_ms
            steps += meter.steps
            too_few += meter.too_few_steps
        stats = controller.stats.summary()
    return RobotResult(robot.index, stats, latencies, steps, too_few, records)


def run_live_group(spec: GroupSpec) -> tuple[list[RobotResult], dict[str, Any]]:
    """Every live robot runs its share of the episodes (robot j: seeds j, j + robots, ...), all at once."""
    assert spec.live is not None
    live = spec.live
    shared: dict[str, Any] = {}
    robots = [LiveRobot(i, live, spec) for i in spec.robots]
    policies = [
        MeteredPolicy(build_policy(spec, shared), r, spec.min_steps, spec.settings.get("steps"))
        for r in robots
    ]
    try:
        dims = [
            warm_up(policy, robot.begin(live.seeds[0]), spec)
            for robot, policy in zip(robots, policies, strict=True)
        ]
        shares = [live.seeds[j :: len(robots)] for j in range(len(robots))]

        def target(j: int, start: float, stop: threading.Event, controllers: list) -> RobotResult:
            # After the fleet's warm-up, at the robot's phase in the fleet's spread.
            sleep_until(start + spec.warmup_s + spec.period * robots[j].index / spec.fleet_size)
            return _episodes(robots[j], policies[j], dims[j], shares[j], spec, controllers)

        return run_group(spec, len(robots), target)
    finally:
        close_policies(shared, [p.policy for p in policies])
        for robot in robots:
            robot.env.close()
