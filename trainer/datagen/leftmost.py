"""The left-most-goal dataset (paper section 5.1): a behaviour policy that picks one of the two goals with
probability 1/2 per episode and jumps to it (s' = s + a, a = g - s plus Gaussian noise proportional to the
distance left), repeating until it is
within reach of a goal or the time limit ends the episode. Reaching the left-most goal is rewarded with 1, so
about half the episodes are optimal and the return tells which.

Episodes are rolled out all at once in numpy with the environment's own rules (`clients.envs.leftmost_goal`), and
a test holds the vectorised roll-out equal to stepping the gymnasium environment.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from clients.envs import LEFTMOST_GOAL, make_env
from clients.envs.leftmost_goal import (
    START_RADIUS,
    TOLERANCE,
    behaviour_actions,
    leftmost_index,
    sample_goals,
)
from trainer.datagen.minari_writer import EpisodeRecord, write_minari_dataset

log = logging.getLogger(__name__)

# Relative behaviour noise: a jump misses by about 10% of the distance left, so episodes take 2-3 jumps and the
# data covers states at every distance from the goals.
DEFAULT_NOISE = 0.1


@dataclass(frozen=True)
class LeftmostSpec:
    # Dimension D of the position, the goals and the action.
    dim: int = 2
    # Discontinuity: goal 2's first coordinate = goal 1's + U(-delta, delta); None draws goal 2 independently.
    delta: float | None = None
    # Training goals are uniform in [-goal_radius, goal_radius]^D.
    goal_radius: float = 0.1
    # Per-coordinate reach tolerance (the Euclidean radius is tolerance * sqrt(D)).
    tolerance: float = TOLERANCE

    def env_kwargs(self) -> dict[str, float | int | None]:
        return {
            "dim": self.dim,
            "delta": self.delta,
            "goal_radius": self.goal_radius,
            "tolerance": self.tolerance,
        }

    def dataset_id(self) -> str:
        # Minari ids allow no dots: 0.1 is written 0p1.
        delta = "indep" if self.delta is None else f"delta{self.delta:g}".replace(".", "p")
        radius = f"{self.goal_radius:g}".replace(".", "p")
        return f"irvs/leftmost/d{self.dim}-{delta}-r{radius}-v0"


def rollout_behaviour(
    spec: LeftmostSpec, episodes: int, *, noise: float, seed: int, horizon: int
) -> list[EpisodeRecord]:
    """Roll out `episodes` behaviour episodes in lockstep; returns one record per episode."""
    rng = np.random.default_rng(seed)
    d = spec.dim
    reach = spec.tolerance * np.sqrt(d)
    pos = rng.uniform(-START_RADIUS, START_RADIUS, size=(episodes, d))
    goals = sample_goals(rng, d, spec.goal_radius, spec.delta, size=episodes)
    target = rng.integers(2, size=episodes)
    best = leftmost_index(goals)
    flat_goals = goals.reshape(episodes, 2 * d)
    obs = [np.concatenate([pos, flat_goals], axis=1)]
    actions, rewards, done_at = [], [], np.full(episodes, -1)
    alive = np.ones(episodes, dtype=bool)
    for t in range(horizon):
        chosen = goals[np.arange(episodes), target]
        act = behaviour_actions(pos, chosen, noise, rng)
        act = act.astype(np.float32).astype(np.float64)  # the env sees the float32 action the dataset stores
        pos = np.where(alive[:, None], pos + act, pos)
        distance = np.linalg.norm(goals - pos[:, None, :], axis=2)
        nearest = np.argmin(distance, axis=1)
        reached = alive & (distance[np.arange(episodes), nearest] <= reach)
        rewards.append(np.where(reached & (nearest == best), 1.0, 0.0))
        actions.append(act)
        obs.append(np.concatenate([pos, flat_goals], axis=1))
        done_at[reached] = t
        alive &= ~reached
    records = []
    for i in range(episodes):
        length = (done_at[i] + 1) if done_at[i] >= 0 else horizon
        terminated = np.zeros(length, dtype=bool)
        truncated = np.zeros(length, dtype=bool)
        if done_at[i] >= 0:
            terminated[-1] = True
        else:
            truncated[-1] = True
        records.append(
            EpisodeRecord(
                observations=np.stack([o[i] for o in obs[: length + 1]]).astype(np.float32),
                actions=np.stack([a[i] for a in actions[:length]]).astype(np.float32),
                rewards=np.array([r[i] for r in rewards[:length]]),
                terminations=terminated,
                truncations=truncated,
            )
        )
    return records


def write_d4rl_hdf5(path: Path, records: list[EpisodeRecord], spec: LeftmostSpec, horizon: int) -> Path:
    """The same episodes as one D4RL-style HDF5 file (flat arrays; episodes end at a terminal or a timeout).
    Minari keeps one HDF5 group per episode, which makes 100,000 one- or two-step episodes slow to write and to
    read back (about 30 s each way per 20,000 here); the flat file loads in seconds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as handle:
        handle["observations"] = np.concatenate([r.observations[:-1] for r in records])
        handle["actions"] = np.concatenate([r.actions for r in records])
        handle["rewards"] = np.concatenate([r.rewards for r in records])
        handle["terminals"] = np.concatenate([r.terminations for r in records])
        handle["timeouts"] = np.concatenate([r.truncations for r in records])
        handle.attrs["env_id"] = LEFTMOST_GOAL
        handle.attrs["max_episode_steps"] = horizon
        handle.attrs["env_kwargs"] = json.dumps(spec.env_kwargs())
    return path


def generate_leftmost(
    out: str,
    *,
    spec: LeftmostSpec | None = None,
    size: int = 100_000,
    noise: float = DEFAULT_NOISE,
    seed: int = 0,
) -> Path:
    """Write `size` behaviour episodes (demonstrations) of the left-most-goal task: a Minari dataset, or a
    D4RL-style HDF5 file when `out` ends in .hdf5 / .h5."""
    spec = spec or LeftmostSpec()
    if size < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    if noise < 0:
        raise ValueError(f"noise must be >= 0, got {noise}")
    env = make_env(LEFTMOST_GOAL, **spec.env_kwargs())
    horizon = int(env.spec.max_episode_steps) if env.spec and env.spec.max_episode_steps else 5
    env.close()
    records = rollout_behaviour(spec, size, noise=noise, seed=seed, horizon=horizon)
    success = np.mean([r.rewards.sum() > 0 for r in records])
    log.info("leftmost D=%d delta=%s: %d episodes, %.1f%% optimal", spec.dim, spec.delta, size, 100 * success)
    if out.endswith((".hdf5", ".h5")):
        return write_d4rl_hdf5(Path(out).expanduser(), records, spec, horizon)
    delta = (
        "independent goals"
        if spec.delta is None
        else f"goal 2's first coordinate = goal 1's + U(-{spec.delta:g}, {spec.delta:g})"
    )
    return write_minari_dataset(
        out,
        spec.dataset_id(),
        records,
        env_id=LEFTMOST_GOAL,
        env_kwargs=spec.env_kwargs(),
        algorithm_name=f"either-goal behaviour policy (p=1/2 each), noise {noise:g}",
        description=f"Left-most-goal navigation, D={spec.dim}, goals uniform in [-{spec.goal_radius:g}, "
        f"{spec.goal_radius:g}]^D, {delta}; reward 1 on reaching the left-most goal.",
        ref_min_score=0.0,
        ref_max_score=1.0,
    )
