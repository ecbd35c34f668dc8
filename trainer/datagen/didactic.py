"""The didactic dataset: a behaviour policy that picks one of the four goals uniformly per episode and heads to
it with Gaussian action noise, so 25% of the episodes are optimal and 75% sub-optimal (paper section 3.2)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clients.console import progress as progress_bar
from clients.envs import FOUR_GOAL_ROOM, make_env
from clients.envs.four_goal_room import GOAL_REWARDS, behaviour_action
from trainer.datagen.minari_writer import EpisodeRecord, write_minari_dataset

DEFAULT_ID = "irvs/fourgoal/uniform-v0"


def generate_didactic(
    out: str, *, episodes: int = 2000, noise: float = 0.3, seed: int = 0, progress: bool = True
) -> Path:
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    env = make_env(FOUR_GOAL_ROOM)
    rng = np.random.default_rng(seed)
    records: list[EpisodeRecord] = []
    for index in progress_bar(range(episodes), desc="didactic episodes", disable=not progress):
        goal = int(rng.integers(len(GOAL_REWARDS)))
        obs, _ = env.reset(seed=seed * 1_000_003 + index)
        observations, actions, rewards, terms, truncs = [obs], [], [], [], []
        while True:
            action = behaviour_action(obs.astype(np.float64), goal, noise, rng)
            obs, reward, terminated, truncated, _ = env.step(action)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            terms.append(terminated)
            truncs.append(truncated)
            if terminated or truncated:
                break
        records.append(
            EpisodeRecord(
                observations=np.asarray(observations, dtype=np.float32),
                actions=np.asarray(actions, dtype=np.float32),
                rewards=np.asarray(rewards),
                terminations=np.asarray(terms),
                truncations=np.asarray(truncs),
                seed=seed * 1_000_003 + index,
            )
        )
    env.close()
    return write_minari_dataset(
        out,
        DEFAULT_ID,
        records,
        env_id=FOUR_GOAL_ROOM,
        algorithm_name=f"uniform-goal behaviour policy, noise {noise}",
        description="Four-goal room: each episode heads to one of four corner goals (rewards 1, 0.5, -0.25, -1) "
        "chosen uniformly.",
        ref_min_score=float(GOAL_REWARDS.min()),
        ref_max_score=float(GOAL_REWARDS.max()),
    )
