"""Run gymnasium / MuJoCo environments with actions from a policy (the service over HTTP or Zenoh, or local).

One environment, one request per step, as a robot would ask. Dict observations are flattened in the key order
the model card records (`obs_keys`), with the same function the trainer used. Each request carries a seed derived
from (seed, episode, step), so a run is reproducible and the same over every transport.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clients.policy import Policy
from service.normalization import normalized_score
from service.observations import flatten_dict_keys, flatten_observation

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
class SimReport:
    env_id: str
    transport: str
    model: str
    episodes: int
    seed: int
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


def request_seed(seed: int, episode: int, step: int) -> int:
    """A per-request sampler seed fixed by (run seed, episode, step)."""
    return int(np.random.SeedSequence([seed, episode, step]).generate_state(1, dtype=np.uint32)[0])


def is_success(info: dict[str, Any]) -> bool:
    """The env's own success flag (`is_success`, `success`), or FrankaKitchen's empty task list."""
    for key in ("is_success", "success"):
        if key in info:
            return bool(np.asarray(info[key]).any())
    if "tasks_to_complete" in info:
        return len(info["tasks_to_complete"]) == 0
    return False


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


def run_episodes(
    policy: Policy,
    env_id: str,
    card: dict[str, Any],
    *,
    episodes: int = 10,
    seed: int = 0,
    max_hz: float | None = None,
    transport: str = "",
    env_kwargs: dict[str, Any] | None = None,
    record_paths: bool = False,
    progress: bool = True,
    on_episode: Callable[[EpisodeStats], None] | None = None,
    **settings: Any,
) -> SimReport:
    """Roll out `episodes` episodes (env seeds seed, seed+1, ...) with one policy call per step."""
    from tqdm import tqdm

    from clients.envs import make_env

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if max_hz is not None and max_hz <= 0:
        raise ValueError(f"max_hz must be > 0, got {max_hz}")
    keys = card.get("obs_keys")
    kwargs = (
        env_kwargs
        if env_kwargs is not None
        else (card.get("env_kwargs") or {})
        if env_id == card.get("env_id")
        else {}
    )
    env = make_env(env_id, **kwargs)
    space = env.action_space
    low = getattr(space, "low", None)
    high = getattr(space, "high", None)
    period = 1.0 / max_hz if max_hz else 0.0
    results: list[EpisodeStats] = []
    all_latencies: list[float] = []
    total_steps = 0
    model = ""
    start = time.monotonic()
    bar = tqdm(total=episodes, desc=f"{env_id} via {transport or 'policy'}", unit="ep", disable=not progress)
    try:
        for episode in range(episodes):
            obs, _ = env.reset(seed=seed + episode)
            policy.reset()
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
            total, steps, latencies = 0.0, 0, []
            path = [flat[:2].tolist()] if record_paths else None
            info: dict[str, Any] = {}
            done = False
            next_tick = time.monotonic()
            while not done:
                result = policy.infer(flat[None], seed=request_seed(seed, episode, steps), **settings)
                model = result.model or model
                latencies.append(result.latency_ms)
                action = result.actions[0]
                if low is not None and high is not None:
                    action = np.clip(action, low, high)
                obs, reward, terminated, truncated, info = env.step(action)
                flat = flatten_observation(obs, keys)
                total += float(reward)
                steps += 1
                done = bool(terminated or truncated)
                if path is not None:
                    path.append(flat[:2].tolist())
                if period:
                    next_tick += period
                    time.sleep(max(0.0, next_tick - time.monotonic()))
            p50, p99 = _percentiles(latencies)
            stats = EpisodeStats(
                episode,
                seed + episode,
                total,
                is_success(info),
                steps,
                p50,
                p99,
                _jsonable(info.get("goal")),
                path,
            )
            results.append(stats)
            all_latencies.extend(latencies)
            total_steps += steps
            if on_episode is not None:
                on_episode(stats)
            bar.update(1)
    finally:
        bar.close()
        env.close()
    wall = time.monotonic() - start
    returns = np.array([r.total_return for r in results])
    p50, p99 = _percentiles(all_latencies)
    return SimReport(
        env_id=env_id,
        transport=transport,
        model=model,
        episodes=episodes,
        seed=seed,
        settings={k: v for k, v in settings.items() if v is not None},
        success_rate=float(np.mean([r.success for r in results])),
        mean_return=float(returns.mean()),
        std_return=float(returns.std()),
        normalized_score=normalized_score(
            float(returns.mean()), card.get("ref_min_score"), card.get("ref_max_score")
        ),
        mean_steps=float(np.mean([r.steps for r in results])),
        latency_p50_ms=p50,
        latency_p99_ms=p99,
        steps_per_s=total_steps / wall if wall > 0 else 0.0,
        results=results,
    )


def plot_paths(report: SimReport, out: Path) -> Path:
    """Draw every recorded episode path (first two observation coordinates), success in green, into a PNG."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ValueError("plotting needs matplotlib: pip install matplotlib (or the trainer extra)") from None
    fig, ax = plt.subplots(figsize=(5, 5))
    for result in report.results:
        if not result.path:
            continue
        xy = np.asarray(result.path)
        ax.plot(xy[:, 0], xy[:, 1], color="tab:green" if result.success else "tab:red", alpha=0.6, lw=1)
        ax.plot(xy[0, 0], xy[0, 1], "k.", ms=3)
    ax.set_title(
        f"{report.env_id} via {report.transport}: success {report.success_rate:.0%} "
        f"({report.episodes} episodes)",
        fontsize=9,
    )
    ax.set_xlabel("obs[0]")
    ax.set_ylabel("obs[1]")
    ax.set_aspect("equal", adjustable="datalim")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return out
