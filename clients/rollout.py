"""Episodes of a gymnasium / MuJoCo environment with actions from any `Policy`: the one episode runner, success
rule, report and normalised score, shared by `irvs-sim` (the service over HTTP or Zenoh), `LocalPolicy` runs and
`trainer eval` (a trained run in-process).

Dict observations are flattened in the key order the model card records (`obs_keys`), with the same function the
trainer used. Each policy call carries a seed derived from the run seed and the (episode, step) of every row it
asks for, so a run is reproducible and, one environment at a time, the same over every transport.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from functools import partial
from typing import Any

import numpy as np

from clients.console import progress as progress_bar
from clients.policy import Policy
from service.protocol.observations import flatten_dict_keys, flatten_observation

log = logging.getLogger(__name__)


@dataclass
class EpisodeStats:
    episode: int
    seed: int
    total_return: float
    success: bool
    steps: int
    latency_p50_ms: float
    latency_p99_ms: float
    # Environment-specific outcome from the final info (e.g. which goal was reached), when present.
    outcome: Any = None
    # First two flattened observation coordinates per step (for path plots), when recorded.
    path: list[list[float]] | None = None


@dataclass
class RolloutReport:
    env_id: str
    # How actions were obtained: http, zenoh-stream, zenoh-query, local, trainer.
    transport: str
    model: str
    episodes: int
    seed: int
    # Sampler settings the run asked for (those not given are the model's defaults).
    settings: dict[str, Any]
    success_rate: float
    mean_return: float
    std_return: float
    # 100 * (R - ref_min) / (ref_max - ref_min) of the mean return, where the card knows reference scores.
    normalized_score: float | None
    mean_steps: float
    latency_p50_ms: float
    latency_p99_ms: float
    # Environment steps per second of wall time, policy calls included.
    steps_per_s: float
    results: list[EpisodeStats] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        out = asdict(self)
        out.pop("results")
        return out

    def to_json(self, with_paths: bool = False) -> str:
        out = asdict(self)
        if not with_paths:
            for result in out["results"]:
                result.pop("path")
        return json.dumps(out, indent=2)


def normalized_score(total_return: float, ref_min: float | None, ref_max: float | None) -> float | None:
    """D4RL's normalised score 100 * (R - min) / (max - min), or None without reference scores."""
    if ref_min is None or ref_max is None or ref_max == ref_min:
        return None
    return 100.0 * (total_return - ref_min) / (ref_max - ref_min)


def is_success(info: dict[str, Any]) -> bool:
    """Whether an episode succeeded, from its last step's info: the env's own flag (`is_success`, `success`), or
    FrankaKitchen's list of tasks still to complete being empty."""
    for key in ("is_success", "success"):
        if key in info:
            return bool(np.asarray(info[key]).any())
    if "tasks_to_complete" in info:
        return len(info["tasks_to_complete"]) == 0
    return False


def request_seed(seed: int, *rows: tuple[int, int]) -> int:
    """The sampler seed of one policy call, fixed by the run seed and the (episode, step) of each row asked for
    (one row: SeedSequence([seed, episode, step]))."""
    entropy = [seed, *(n for row in rows for n in row)]
    return int(np.random.SeedSequence(entropy).generate_state(1, dtype=np.uint32)[0])


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def _percentiles(values: list[float]) -> tuple[float, float]:
    if not values:
        return 0.0, 0.0
    return float(np.percentile(values, 50)), float(np.percentile(values, 99))


@dataclass(frozen=True)
class RolloutSettings:
    """How `run_episodes` rolls out: which episodes, how many environments at once, the pace, warm starts, what it
    records, and the sampler settings every policy call asks for."""

    # Episodes to roll out, on env seeds seed, seed + 1, ...; `seed` also fixes every call's sampler seed.
    episodes: int = 10
    seed: int = 0
    # Environments stepping in lockstep, one policy call for all live ones per step (1: one request per step, as
    # a robot asks).
    parallel: int = 1
    # At most this many policy calls per second (None: as fast as the answers come).
    max_hz: float | None = None
    # How actions are obtained, for the report: http, zenoh-stream, zenoh-query, local, trainer.
    transport: str = ""
    # The environment's constructor arguments (None: the card's, when the card is of this environment).
    env_kwargs: dict[str, Any] | None = None
    # Options of every reset (e.g. the left-most-goal task's goal radius).
    reset_options: dict[str, Any] | None = None
    # Record the first two flattened observation coordinates of every step (path plots).
    record_paths: bool = False
    # A progress bar over environment steps.
    progress: bool = True
    # Warm starts: each episode its own session `{sessions}/{episode}`, so every step after an episode's first
    # starts from the chains its last step kept; the live episodes then ask one request each per step (a
    # session's chains are one block of rows), concurrently (a service merges them into one sampler call), with
    # the per-row seeds of `parallel=1`.
    sessions: str | None = None
    # The Langevin steps of an episode's first request under `sessions` (its session has no chains yet), where
    # the other requests ask for the sampler's `steps`.
    first_steps: int | None = None
    # Sampler settings of every policy call (eta_inv, num_samples, steps, select, ...; a None is the model's).
    sampler: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        if self.parallel < 1:
            raise ValueError(f"parallel must be >= 1, got {self.parallel}")
        if self.max_hz is not None and self.max_hz <= 0:
            raise ValueError(f"max_hz must be > 0, got {self.max_hz}")

    def asked(self) -> dict[str, Any]:
        """What the run asked for, as its report records it (sampler settings not given are the model's)."""
        return {
            **{k: v for k, v in self.sampler.items() if v is not None},
            **({"sessions": self.sessions} if self.sessions is not None else {}),
            **({"first_steps": self.first_steps} if self.first_steps and self.sessions is not None else {}),
        }


@dataclass
class _Episode:
    index: int
    obs: np.ndarray
    total: float = 0.0
    steps: int = 0
    latencies: list[float] = field(default_factory=list)
    path: list[list[float]] | None = None


def run_episodes(
    policy: Policy,
    env_id: str,
    card: dict[str, Any],
    settings: RolloutSettings | None = None,
    *,
    on_episode: Callable[[EpisodeStats], None] | None = None,
) -> RolloutReport:
    """Roll out `settings.episodes` episodes of `env_id` with actions from `policy` (`RolloutSettings` says how).
    `card` is the model card (or any dict with its `obs_dim`, `obs_keys`, `env_id`, `env_kwargs`,
    `ref_min_score`, `ref_max_score`). `on_episode(stats)` is called as each episode ends."""
    rollout = _Rollout(policy, env_id, card, settings or RolloutSettings(), on_episode)
    try:
        rollout.run()
    finally:
        rollout.close()
    return rollout.report()


class _Rollout:
    """One `run_episodes` call: its environments, the live episodes (one per environment slot) and the ended ones."""

    def __init__(
        self,
        policy: Policy,
        env_id: str,
        card: dict[str, Any],
        settings: RolloutSettings,
        on_episode: Callable[[EpisodeStats], None] | None,
    ) -> None:
        # gymnasium (the sim extra) only where episodes run: trainer.run imports this module for normalized_score.
        from clients.envs import make_env

        self.policy, self.env_id, self.card, self.settings = policy, env_id, card, settings
        self.on_episode = on_episode
        env_kwargs = settings.env_kwargs
        if env_kwargs is None:
            env_kwargs = (card.get("env_kwargs") or {}) if env_id == card.get("env_id") else {}
        self.envs = [make_env(env_id, **env_kwargs) for _ in range(min(settings.parallel, settings.episodes))]
        space = self.envs[0].action_space
        self.low, self.high = getattr(space, "low", None), getattr(space, "high", None)
        self.results: list[EpisodeStats | None] = [None] * settings.episodes
        self.live: dict[int, _Episode] = {}  # env slot -> its episode
        self.next_episode = 0
        self.latencies: list[float] = []
        self.total_steps = 0
        self.model = ""
        self.start_time = time.monotonic()
        # The bar counts environment steps, not episodes: episodes in lockstep all finish near the end. An
        # episode that ends before the time limit adds its unused steps, so the bar ends at episodes x limit.
        spec = self.envs[0].spec
        self.limit = getattr(spec, "max_episode_steps", None) if spec is not None else None
        self.bar = progress_bar(
            total=settings.episodes * self.limit if self.limit else None,
            desc=f"{env_id} via {settings.transport or 'policy'} ({settings.episodes} episodes)",
            unit="step",
            disable=not settings.progress,
        )
        # Threads for the live episodes' concurrent requests in session mode.
        self.askers = (
            ThreadPoolExecutor(len(self.envs), thread_name_prefix="irvs-rollout")
            if settings.sessions and len(self.envs) > 1
            else None
        )

    def run(self) -> None:
        """Every episode to its end: each step, one ask for the live episodes, then each environment's step."""
        period = 1.0 / self.settings.max_hz if self.settings.max_hz else 0.0
        self.policy.reset()
        for slot in range(len(self.envs)):
            self._start(slot)
        next_tick = time.monotonic()
        while self.live:
            slots = sorted(self.live)
            answers, latency = self._ask(slots)
            self.latencies.append(latency)
            self.bar.update(len(slots))
            for slot, action in zip(slots, answers, strict=True):
                self._step(slot, action, latency)
            if period:
                next_tick += period
                time.sleep(max(0.0, next_tick - time.monotonic()))

    def close(self) -> None:
        self.bar.close()
        if self.askers is not None:
            self.askers.shutdown()
        for env in self.envs:
            env.close()

    def _flat_obs(self, obs: Any) -> np.ndarray:
        keys = self.card.get("obs_keys")
        if isinstance(obs, dict) and keys is None:
            raise ValueError(
                f"{self.env_id} gives dict observations ({', '.join(flatten_dict_keys(obs))}) but the model card "
                "records no obs_keys: the model was trained on flat observations of another environment"
            )
        flat = flatten_observation(obs, keys)
        if flat.shape[0] != self.card["obs_dim"]:
            raise ValueError(
                f"{self.env_id} gives {flat.shape[0]} observation numbers after flattening (keys {keys}), but the "
                f"model expects obs_dim {self.card['obs_dim']}; is this the environment it was trained on?"
            )
        return flat

    def _start(self, slot: int) -> None:
        """The next episode in environment `slot`."""
        obs, _ = self.envs[slot].reset(
            seed=self.settings.seed + self.next_episode, options=self.settings.reset_options
        )
        flat = self._flat_obs(obs)
        path = [flat[:2].tolist()] if self.settings.record_paths else None
        self.live[slot] = _Episode(self.next_episode, flat, path=path)
        self.next_episode += 1

    def _ask(self, slots: list[int]) -> tuple[np.ndarray, float]:
        """The actions of the live episodes in `slots` (in that order) and the call's latency in ms: one call for
        all of them, or under `sessions` one one-row request per episode, concurrently (their mean latency)."""
        settings, live = self.settings, self.live
        batch = np.stack([live[s].obs for s in slots])
        if settings.sessions is None:
            call_seed = request_seed(settings.seed, *((live[s].index, live[s].steps) for s in slots))
            result = self.policy.infer(batch, seed=call_seed, **settings.sampler)
            self.model = result.model or self.model
            return result.actions, result.latency_ms
        calls = [
            partial(
                self.policy.infer,
                batch[i : i + 1],
                seed=request_seed(settings.seed, (live[s].index, live[s].steps)),
                session=f"{settings.sessions}/{live[s].index}",
                **{
                    **settings.sampler,
                    **({"steps": settings.first_steps} if settings.first_steps and not live[s].steps else {}),
                },
            )
            for i, s in enumerate(slots)
        ]
        replies = list(self.askers.map(lambda call: call(), calls)) if self.askers else [calls[0]()]
        self.model = replies[0].model or self.model
        return np.concatenate([r.actions for r in replies]), float(np.mean([r.latency_ms for r in replies]))

    def _step(self, slot: int, action: np.ndarray, latency: float) -> None:
        """One environment step of the episode in `slot`; an episode that ends is recorded and the next starts."""
        episode = self.live[slot]
        if self.low is not None and self.high is not None:
            action = np.clip(action, self.low, self.high)
        obs, reward, terminated, truncated, info = self.envs[slot].step(action)
        episode.obs = self._flat_obs(obs)
        episode.total += float(reward)
        episode.steps += 1
        episode.latencies.append(latency)
        if episode.path is not None:
            episode.path.append(episode.obs[:2].tolist())
        if terminated or truncated:
            self._end(slot, info)

    def _end(self, slot: int, info: dict[str, Any]) -> None:
        episode = self.live.pop(slot)
        p50, p99 = _percentiles(episode.latencies)
        stats = EpisodeStats(
            episode.index,
            self.settings.seed + episode.index,
            episode.total,
            is_success(info),
            episode.steps,
            p50,
            p99,
            _jsonable(info.get("goal")),
            episode.path,
        )
        self.results[episode.index] = stats
        self.total_steps += episode.steps
        if self.on_episode is not None:
            self.on_episode(stats)
        if self.limit and episode.steps < self.limit:
            self.bar.update(self.limit - episode.steps)
        if self.next_episode < self.settings.episodes:
            self.policy.reset()
            self._start(slot)

    def report(self) -> RolloutReport:
        wall = time.monotonic() - self.start_time
        done = [r for r in self.results if r is not None]
        returns = np.array([r.total_return for r in done])
        p50, p99 = _percentiles(self.latencies)
        return RolloutReport(
            env_id=self.env_id,
            transport=self.settings.transport,
            model=self.model,
            episodes=self.settings.episodes,
            seed=self.settings.seed,
            settings=self.settings.asked(),
            success_rate=float(np.mean([r.success for r in done])),
            mean_return=float(returns.mean()),
            std_return=float(returns.std()),
            normalized_score=normalized_score(
                float(returns.mean()), self.card.get("ref_min_score"), self.card.get("ref_max_score")
            ),
            mean_steps=float(np.mean([r.steps for r in done])),
            latency_p50_ms=p50,
            latency_p99_ms=p99,
            steps_per_s=self.total_steps / wall if wall > 0 else 0.0,
            results=done,
        )
