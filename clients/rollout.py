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
    *,
    episodes: int = 10,
    seed: int = 0,
    parallel: int = 1,
    max_hz: float | None = None,
    transport: str = "",
    env_kwargs: dict[str, Any] | None = None,
    reset_options: dict[str, Any] | None = None,
    record_paths: bool = False,
    progress: bool = True,
    on_episode: Callable[[EpisodeStats], None] | None = None,
    sessions: str | None = None,
    first_steps: int | None = None,
    **settings: Any,
) -> RolloutReport:
    """Roll out `episodes` episodes (env seeds seed, seed+1, ...). `parallel` environments step in lockstep, one
    policy call for all live ones per step (1: one request per step, as a robot asks). `card` is the model card
    (or any dict with its `obs_dim`, `obs_keys`, `env_id`, `env_kwargs`, `ref_min_score`, `ref_max_score`).
    `sessions`: warm starts, each episode its own session `{sessions}/{episode}`, so every step after an
    episode's first starts from the chains its last step kept; the live episodes then ask one request each per
    step (a session's chains are one block of rows), concurrently (a service merges them into one sampler call),
    with the per-row seeds of `parallel=1`. `first_steps`: the Langevin steps of an episode's first request (its
    session has no chains yet), where the other requests ask for `steps`."""
    from clients.console import progress as progress_bar
    from clients.envs import make_env

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if parallel < 1:
        raise ValueError(f"parallel must be >= 1, got {parallel}")
    if max_hz is not None and max_hz <= 0:
        raise ValueError(f"max_hz must be > 0, got {max_hz}")
    keys = card.get("obs_keys")
    if env_kwargs is None:
        env_kwargs = (card.get("env_kwargs") or {}) if env_id == card.get("env_id") else {}
    envs = [make_env(env_id, **env_kwargs) for _ in range(min(parallel, episodes))]
    space = envs[0].action_space
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    period = 1.0 / max_hz if max_hz else 0.0
    results: list[EpisodeStats | None] = [None] * episodes
    live: dict[int, _Episode] = {}  # env slot -> its episode
    next_episode = 0
    all_latencies: list[float] = []
    total_steps = 0
    model = ""

    def flat_obs(obs: Any) -> np.ndarray:
        if isinstance(obs, dict) and keys is None:
            raise ValueError(
                f"{env_id} gives dict observations ({', '.join(flatten_dict_keys(obs))}) but the model card "
                "records no obs_keys: the model was trained on flat observations of another environment"
            )
        flat = flatten_observation(obs, keys)
        if flat.shape[0] != card["obs_dim"]:
            raise ValueError(
                f"{env_id} gives {flat.shape[0]} observation numbers after flattening (keys {keys}), but the "
                f"model expects obs_dim {card['obs_dim']}; is this the environment it was trained on?"
            )
        return flat

    def start(slot: int) -> None:
        nonlocal next_episode
        obs, _ = envs[slot].reset(seed=seed + next_episode, options=reset_options)
        flat = flat_obs(obs)
        live[slot] = _Episode(next_episode, flat, path=[flat[:2].tolist()] if record_paths else None)
        next_episode += 1

    start_time = time.monotonic()
    # The bar counts environment steps, not episodes: episodes in lockstep all finish near the end. An episode
    # that ends before the time limit adds its unused steps, so the bar ends at episodes x limit.
    limit = getattr(envs[0].spec, "max_episode_steps", None) if envs[0].spec is not None else None
    bar = progress_bar(
        total=episodes * limit if limit else None,
        desc=f"{env_id} via {transport or 'policy'} ({episodes} episodes)",
        unit="step",
        disable=not progress,
    )
    # Threads for the live episodes' concurrent requests in session mode.
    askers = (
        ThreadPoolExecutor(len(envs), thread_name_prefix="irvs-rollout")
        if sessions and len(envs) > 1
        else None
    )
    try:
        policy.reset()
        for slot in range(len(envs)):
            start(slot)
        next_tick = time.monotonic()
        while live:
            slots = sorted(live)
            batch = np.stack([live[s].obs for s in slots])
            if sessions is None:
                call_seed = request_seed(seed, *((live[s].index, live[s].steps) for s in slots))
                result = policy.infer(batch, seed=call_seed, **settings)
                answers, latency = result.actions, result.latency_ms
                model = result.model or model
            else:
                calls = [
                    partial(
                        policy.infer,
                        batch[i : i + 1],
                        seed=request_seed(seed, (live[s].index, live[s].steps)),
                        session=f"{sessions}/{live[s].index}",
                        **{
                            **settings,
                            **({"steps": first_steps} if first_steps and not live[s].steps else {}),
                        },
                    )
                    for i, s in enumerate(slots)
                ]
                replies = list(askers.map(lambda call: call(), calls)) if askers else [calls[0]()]
                answers = np.concatenate([r.actions for r in replies])
                latency = float(np.mean([r.latency_ms for r in replies]))
                model = replies[0].model or model
            all_latencies.append(latency)
            bar.update(len(slots))
            for slot, action in zip(slots, answers, strict=True):
                episode = live[slot]
                if low is not None and high is not None:
                    action = np.clip(action, low, high)
                obs, reward, terminated, truncated, info = envs[slot].step(action)
                episode.obs = flat_obs(obs)
                episode.total += float(reward)
                episode.steps += 1
                episode.latencies.append(latency)
                if episode.path is not None:
                    episode.path.append(episode.obs[:2].tolist())
                if not (terminated or truncated):
                    continue
                p50, p99 = _percentiles(episode.latencies)
                stats = EpisodeStats(
                    episode.index,
                    seed + episode.index,
                    episode.total,
                    is_success(info),
                    episode.steps,
                    p50,
                    p99,
                    _jsonable(info.get("goal")),
                    episode.path,
                )
                results[episode.index] = stats
                total_steps += episode.steps
                del live[slot]
                if on_episode is not None:
                    on_episode(stats)
                if limit and episode.steps < limit:
                    bar.update(limit - episode.steps)
                if next_episode < episodes:
                    policy.reset()
                    start(slot)
            if period:
                next_tick += period
                time.sleep(max(0.0, next_tick - time.monotonic()))
    finally:
        bar.close()
        if askers is not None:
            askers.shutdown()
        for env in envs:
            env.close()
    wall = time.monotonic() - start_time
    done = [r for r in results if r is not None]
    returns = np.array([r.total_return for r in done])
    p50, p99 = _percentiles(all_latencies)
    return RolloutReport(
        env_id=env_id,
        transport=transport,
        model=model,
        episodes=episodes,
        seed=seed,
        settings={
            **{k: v for k, v in settings.items() if v is not None},
            **({"sessions": sessions} if sessions is not None else {}),
            **({"first_steps": first_steps} if first_steps and sessions is not None else {}),
        },
        success_rate=float(np.mean([r.success for r in done])),
        mean_return=float(returns.mean()),
        std_return=float(returns.std()),
        normalized_score=normalized_score(
            float(returns.mean()), card.get("ref_min_score"), card.get("ref_max_score")
        ),
        mean_steps=float(np.mean([r.steps for r in done])),
        latency_p50_ms=p50,
        latency_p99_ms=p99,
        steps_per_s=total_steps / wall if wall > 0 else 0.0,
        results=done,
    )
