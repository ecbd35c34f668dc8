"""PointMaze datasets of mixed expertise, made the way D4RL's maze2d and Minari's pointmaze data were: a waypoint
planner over the maze cells and a PD controller, with Gaussian action noise, clipped to the action box.

Variants (per episode the env draws a start and a goal; observations are the env's dicts):
    expert   goal-directed, action noise sigma 0.1
    noisy    goal-directed, action noise sigma 0.5
    mixed    a third expert, a third noisy, a third goal-agnostic wandering (the controller heads for random cells
             and ignores the goal), so returns spread from none to expert

The reward is the env's sparse one (1 per step within 0.45 of the goal; the task continues after reaching it), so
the return counts steps spent at the goal. The reference scores recorded with the dataset are the mean returns
of a uniform random policy (min) and the noise-free planner (max) over `ref_episodes` episodes of their own seeds.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from clients.console import progress as progress_bar
from clients.envs import make_env
from trainer.datagen.maze_planner import MazeGeometry, WaypointController, free_cells
from trainer.datagen.minari_writer import EpisodeRecord, write_minari_dataset
from trainer.datagen.variants import MAZES, POINTMAZE_VARIANTS

log = logging.getLogger(__name__)

VARIANTS = POINTMAZE_VARIANTS
Behaviour = Literal["expert", "noisy", "wander", "random"]

# Action-noise std of each behaviour (the sigma = 0.5 for the noisy one).
NOISE = {"expert": 0.1, "noisy": 0.5, "wander": 0.1, "random": 0.0}
# A wandering episode picks a new random cell once it is this close to the current one.
WANDER_REACHED = 0.5
# Episode seeds of the reference rollouts are offset so they never coincide with the data's.
REF_SEED_OFFSET = 10_000_000


def default_id(maze: str, variant: str) -> str:
    return f"irvs/pointmaze/{maze}-{variant}-v0"


@dataclass
class EpisodeStats:
    behaviour: str
    total_return: float


def controller_for(env: Any) -> WaypointController:
    maze = env.unwrapped.maze
    geometry = MazeGeometry([list(row) for row in maze.maze_map], float(maze.maze_size_scaling))
    low, high = env.action_space.low, env.action_space.high
    return WaypointController(geometry, action_low=float(low.min()), action_high=float(high.max()))


def rollout(
    env: Any,
    controller: WaypointController,
    behaviour: Behaviour,
    seed: int,
    rng: np.random.Generator,
    noise: float | None = None,
) -> EpisodeRecord:
    """One episode of `behaviour` from env.reset(seed=seed); noise defaults to the behaviour's."""
    sigma = NOISE[behaviour] if noise is None else noise
    obs, _ = env.reset(seed=seed)
    cells = sorted(free_cells(controller.geometry.maze_map))
    wander_target = controller.geometry.cell_to_xy(cells[int(rng.integers(len(cells)))])
    low, high = env.action_space.low, env.action_space.high
    observations: list[dict[str, np.ndarray]] = [obs]
    actions, rewards, terms, truncs = [], [], [], []
    while True:
        position, velocity = obs["observation"][:2], obs["observation"][2:4]
        if behaviour == "random":
            action = rng.uniform(low, high)
        else:
            if behaviour == "wander":
                if np.linalg.norm(position - wander_target) < WANDER_REACHED:
                    wander_target = controller.geometry.cell_to_xy(cells[int(rng.integers(len(cells)))])
                target = wander_target
            else:
                target = obs["desired_goal"]
            action = controller.act(position, velocity, target)
            if sigma > 0:
                action = np.clip(action + sigma * rng.standard_normal(action.shape), low, high)
        obs, reward, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(float(reward))
        terms.append(bool(terminated))
        truncs.append(bool(truncated))
        if terminated or truncated:
            break
    return EpisodeRecord(
        observations={
            key: np.asarray([o[key] for o in observations], dtype=np.float64) for key in observations[0]
        },
        actions=np.asarray(actions, dtype=np.float32),
        rewards=np.asarray(rewards),
        terminations=np.asarray(terms),
        truncations=np.asarray(truncs),
        seed=seed,
    )


def behaviours_for(variant: str, episodes: int, rng: np.random.Generator) -> list[Behaviour]:
    if variant == "expert":
        return ["expert"] * episodes
    if variant == "noisy":
        return ["noisy"] * episodes
    if variant == "mixed":
        mix: list[Behaviour] = ["expert", "noisy", "wander"]
        return [mix[int(i)] for i in rng.integers(len(mix), size=episodes)]
    raise ValueError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")


def reference_scores(
    env: Any, controller: WaypointController, episodes: int, seed: int
) -> tuple[float, float]:
    """(random-policy mean return, noise-free planner mean return) over `episodes` episodes each."""
    rng = np.random.default_rng(seed + REF_SEED_OFFSET)
    base = seed * 1_000_003 + REF_SEED_OFFSET
    random_returns = [
        rollout(env, controller, "random", base + i, rng).rewards.sum() for i in range(episodes)
    ]
    expert_returns = [
        rollout(env, controller, "expert", base + i, rng, noise=0.0).rewards.sum() for i in range(episodes)
    ]
    return float(np.mean(random_returns)), float(np.mean(expert_returns))


def generate_pointmaze(
    out: str,
    *,
    maze: str = "umaze",
    variant: str = "mixed",
    episodes: int = 300,
    seed: int = 0,
    ref_episodes: int = 20,
    progress: bool = True,
) -> Path:
    if maze not in MAZES:
        raise ValueError(f"maze must be one of {', '.join(MAZES)}, got {maze!r}")
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    if episodes < 1 or ref_episodes < 1:
        raise ValueError(f"episodes and ref_episodes must be >= 1, got {episodes}, {ref_episodes}")
    env_id = MAZES[maze]
    env = make_env(env_id)
    controller = controller_for(env)
    rng = np.random.default_rng(seed)
    plan = behaviours_for(variant, episodes, rng)
    records: list[EpisodeRecord] = []
    stats: list[EpisodeStats] = []
    for index, behaviour in enumerate(
        progress_bar(plan, desc=f"pointmaze {maze} {variant}", disable=not progress)
    ):
        record = rollout(env, controller, behaviour, seed * 1_000_003 + index, rng)
        records.append(record)
        stats.append(EpisodeStats(behaviour, float(record.rewards.sum())))
    ref_min, ref_max = reference_scores(env, controller, ref_episodes, seed)
    env.close()
    for name in sorted({s.behaviour for s in stats}):
        returns = [s.total_return for s in stats if s.behaviour == name]
        log.info("%s: %d episodes, mean return %.1f", name, len(returns), float(np.mean(returns)))
    log.info("reference scores: random %.2f, planner %.2f", ref_min, ref_max)
    return write_minari_dataset(
        out,
        default_id(maze, variant),
        records,
        env_id=env_id,
        algorithm_name=f"BFS waypoint planner + PD controller (kp 10, kd 1), {variant} "
        f"(noise: expert {NOISE['expert']}, noisy {NOISE['noisy']}, wander {NOISE['wander']})",
        description=f"{env_id}, {variant}: sparse reward (1 per step within 0.45 of the goal). Reference "
        "scores: uniform random policy (min) and the noise-free planner (max).",
        ref_min_score=ref_min,
        ref_max_score=ref_max,
    )
