"""Offline evaluation: roll out a trained policy in its environment, many episodes in lockstep so that one policy
call (one batched Langevin run) serves every live episode at each step."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from clients.envs import make_env
from service.observations import flatten_observation
from service.protocol.sampler import SamplerSpec
from trainer.run import TrainedPolicy


@dataclass
class EpisodeResult:
    total_return: float
    steps: int
    success: bool
    # Environment-specific outcome from the final info (e.g. which goal was reached), when present.
    outcome: Any = None


@dataclass
class EvalReport:
    env_id: str
    episodes: int
    eta_inv: float
    select: str
    mean_return: float
    std_return: float
    success_rate: float
    normalized_score: float | None
    mean_steps: float
    results: list[EpisodeResult] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        out = asdict(self)
        out.pop("results")
        return out

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)


def policy_spec(policy: TrainedPolicy, **overrides: Any) -> SamplerSpec:
    """The run's inference sampler settings with per-call overrides (None values are ignored)."""
    return policy.config.inference.replace(**overrides)


def act_raw(
    policy: TrainedPolicy, obs: np.ndarray, spec: SamplerSpec, generator: torch.Generator
) -> tuple[np.ndarray, np.ndarray | None]:
    """Raw observations [B, obs_dim] -> raw actions [B, act_dim] (clipped to the env's bounds) and raw returns."""
    out = policy.algorithm.act(torch.as_tensor(obs, dtype=torch.float32), spec, generator)
    norm = policy.normalization
    action = norm.denormalize_action(out.action.numpy())
    info = policy.dataset
    if info.env_action_low is not None and info.env_action_high is not None:
        action = np.clip(action, info.env_action_low, info.env_action_high)
    ret = norm.denormalize_return(out.ret.numpy()) if out.ret is not None else None
    return action, ret


def _success(info: dict[str, Any]) -> bool:
    for key in ("is_success", "success"):
        if key in info:
            return bool(np.asarray(info[key]).any())
    return False


def evaluate(
    policy: TrainedPolicy,
    *,
    env_id: str | None = None,
    episodes: int = 20,
    seed: int = 0,
    parallel: int = 64,
    progress: bool = True,
    reset_options: dict[str, Any] | None = None,
    **sampler_overrides: Any,
) -> EvalReport:
    """Roll out `episodes` episodes (seeds seed, seed+1, ...) with at most `parallel` envs alive at once."""
    env_id = env_id or policy.dataset.env_id
    if env_id is None:
        raise ValueError("the run's dataset records no environment; pass --env with a gymnasium id")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    spec = policy_spec(policy, **sampler_overrides)
    kwargs = policy.dataset.env_kwargs if env_id == policy.dataset.env_id else {}
    generator = torch.Generator().manual_seed(seed)
    keys = policy.dataset.obs_keys
    results: list[EpisodeResult] = [None] * episodes  # type: ignore[list-item]
    envs = [make_env(env_id, **kwargs) for _ in range(min(parallel, episodes))]
    bar = tqdm(total=episodes, desc=f"eval {env_id}", disable=not progress, unit="ep")
    next_episode = 0
    live: dict[int, dict[str, Any]] = {}  # env slot -> episode state

    def start(slot: int) -> None:
        nonlocal next_episode
        obs, _ = envs[slot].reset(seed=seed + next_episode, options=reset_options)
        live[slot] = {"index": next_episode, "obs": flatten_observation(obs, keys), "return": 0.0, "steps": 0}
        next_episode += 1

    for slot in range(len(envs)):
        start(slot)
    while live:
        slots = sorted(live)
        obs = np.stack([live[s]["obs"] for s in slots])
        actions, _ = act_raw(policy, obs, spec, generator)
        for slot, action in zip(slots, actions, strict=True):
            state = live[slot]
            obs_next, reward, terminated, truncated, info = envs[slot].step(action)
            state["return"] += float(reward)
            state["steps"] += 1
            state["obs"] = flatten_observation(obs_next, keys)
            if terminated or truncated:
                results[state["index"]] = EpisodeResult(
                    state["return"], state["steps"], _success(info), _jsonable(info.get("goal"))
                )
                del live[slot]
                bar.update(1)
                if next_episode < episodes:
                    start(slot)
    bar.close()
    for env in envs:
        env.close()
    returns = np.array([r.total_return for r in results])
    mean_return = float(returns.mean())
    return EvalReport(
        env_id=env_id,
        episodes=episodes,
        eta_inv=spec.eta_inv,
        select=spec.select,
        mean_return=mean_return,
        std_return=float(returns.std()),
        success_rate=float(np.mean([r.success for r in results])),
        normalized_score=policy.dataset.normalized_score(mean_return),
        mean_steps=float(np.mean([r.steps for r in results])),
        results=results,
    )


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value
