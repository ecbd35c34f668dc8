"""`trainer eval`: a trained run is one more client. `TorchPolicy` puts the run's algorithm behind the clients'
`Policy` interface, and `evaluate` rolls it out with the clients' episode runner (`clients.rollout`), so success,
returns, reports and normalised scores follow the same rules as `irvs-sim`. Many episodes step in lockstep, so one
policy call (one batched Langevin run) serves every live episode at each step."""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import torch

from clients.policy import ActResult, as_observation_batch
from clients.rollout import RolloutReport, RolloutSettings, run_episodes
from service.protocol.sampler import SamplerSpec
from trainer.run import TrainedPolicy


def policy_spec(policy: TrainedPolicy, **overrides: Any) -> SamplerSpec:
    """The run's inference sampler settings with per-call overrides (None values are ignored)."""
    return policy.config.inference.replace(**overrides)


def act_raw(
    policy: TrainedPolicy, obs: np.ndarray, spec: SamplerSpec, generator: torch.Generator | None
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


def reported_sampler(spec: SamplerSpec) -> dict[str, Any]:
    """The sampler settings a rollout report records: those a user chooses at inference."""
    return {
        "eta_inv": spec.eta_inv,
        "num_samples": spec.num_samples,
        "steps": spec.steps,
        "select": spec.select,
    }


class TorchPolicy:
    """A trained run in-process (torch), behind the `Policy` interface. Settings are `SamplerSpec` fields; a
    seed seeds the call's own generator."""

    def __init__(self, policy: TrainedPolicy, **defaults: Any) -> None:
        self.policy = policy
        self.spec = policy_spec(policy, **defaults)
        self.name = policy.run_dir.name

    def card(self) -> dict[str, Any]:
        """What the episode runner reads from a model card, from the run's dataset facts."""
        return dataclasses.asdict(self.policy.dataset)

    def infer(self, observations: Any, *, seed: int | None = None, **settings: Any) -> ActResult:
        start = time.monotonic()
        generator = torch.Generator().manual_seed(seed) if seed is not None else None
        actions, returns = act_raw(
            self.policy, as_observation_batch(observations), self.spec.replace(**settings), generator
        )
        elapsed = (time.monotonic() - start) * 1e3
        return ActResult(
            actions=actions.astype(np.float32),
            returns=returns,
            energies=None,
            model=self.name,
            timing={"queue_ms": 0.0, "sampler_ms": elapsed},
            latency_ms=elapsed,
        )

    def reset(self) -> None:
        """Nothing to forget: sampling is stateless per call."""


def evaluate(
    policy: TrainedPolicy,
    *,
    env_id: str | None = None,
    episodes: int = 20,
    seed: int = 0,
    parallel: int = 64,
    progress: bool = True,
    reset_options: dict[str, Any] | None = None,
    record_paths: bool = False,
    **sampler_overrides: Any,
) -> RolloutReport:
    """Roll out `episodes` episodes (seeds seed, seed+1, ...) with at most `parallel` envs alive at once. The
    report's `settings` are the sampler settings in force (the run's, with the overrides); `record_paths`: each
    episode's result keeps its path (the first two observation coordinates of every step)."""
    env_id = env_id or policy.dataset.env_id
    if env_id is None:
        raise ValueError("the run's dataset records no environment; pass --env with a gymnasium id")
    local = TorchPolicy(policy, **sampler_overrides)
    spec = local.spec
    settings = RolloutSettings(
        episodes=episodes,
        seed=seed,
        parallel=parallel,
        transport="trainer",
        reset_options=reset_options,
        record_paths=record_paths,
        progress=progress,
        sampler=reported_sampler(spec),
    )
    return run_episodes(local, env_id, local.card(), settings)
