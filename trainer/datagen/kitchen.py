"""FrankaKitchen-v1 datasets made the way D4RL's three kitchen datasets are split, from the scripted controller
(trainer.datagen.kitchen_controller) with Gaussian action noise instead of human teleoperation.

Every episode starts from a seeded perturbation of the env's fixed reset state (clients.envs.reset_noise: robot
joints up to 0.05 rad, kettle and slide cabinet up to 5 mm), so no two episodes are alike.

The env is made with the four D4RL target tasks (microwave, kettle, light switch, slide cabinet), so the reward is
the number of target tasks completed at that step (each counts once) and an episode's return is 0-4.

Like D4RL's demonstrations, every episode works four objects one after another, and the target tasks it does come
in the complete order; in partial and mixed some of the four are other objects (the burner knobs, the hinge
cabinet: touched, not worked; kitchen_controller.OTHER_TASKS). So episodes share prefixes and part ways where one
goes on to the next target task and another to some other object, as D4RL's do:

    complete   every episode runs the four tasks in the complete order
    partial    half the episodes run the four in order; in the rest one or two of the four (at random places in
               the order) are replaced by another object
    mixed      one to three of the four are replaced by another object: never all four, though every target task
               follows its predecessor somewhere in the data (a policy must stitch to do all four)

Episodes that are not the complete four then reach for random hand positions until the env's step budget, so they
end where evaluation episodes end. Reference scores are D4RL's: 0 and 4.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from clients.console import progress as progress_bar
from clients.envs import make_env
from clients.envs.reset_noise import DEFAULT_RESET_NOISE
from trainer.datagen.kitchen_controller import COMPLETE_ORDER, OTHER_TASKS, KitchenController
from trainer.datagen.kitchen_ik import FINGER_OPEN, FrankaIK
from trainer.datagen.minari_writer import EpisodeRecord, write_minari_dataset

log = logging.getLogger(__name__)

ENV_ID = "irvs/FrankaKitchen-v1"
# Seeded initial-state noise (clients.envs.reset_noise): every episode starts from its own perturbed state, and
# evaluation, which makes the env from the dataset's kwargs, draws its starts the same way.
ENV_KWARGS: dict[str, Any] = {
    "tasks_to_complete": list(COMPLETE_ORDER),
    "reset_noise": dict(DEFAULT_RESET_NOISE),
}
VARIANTS = ("complete", "partial", "mixed")
# Hand positions for goal-agnostic reaching: a box in front of the counter, clear of the objects' handles.
WANDER_LOW = np.array([-0.6, 0.1, 1.9])
WANDER_HIGH = np.array([0.1, 0.45, 2.3])
# A reaching target counts as reached this close (m), or after this many steps.
WANDER_REACHED = 0.05
WANDER_STEPS = 25
# Std of the Gaussian action noise (action units). At 0.05 the script still finishes all four tasks within the
# 280-step limit; at 0.1 it mostly finishes three.
DEFAULT_NOISE = 0.05
# Steps of each episode that the partial/mixed reaching fills up to: the env's own limit, so these episodes end
# where evaluation episodes end (a time-limit truncation at 280), not earlier.
MIXED_EPISODE_STEPS = 280


def default_id(variant: str) -> str:
    # v1: partial and mixed replace target tasks by other objects in the complete order (v0: random subsets of the
    # target tasks in random orders).
    return f"irvs/kitchen/{variant}-v1"


def make_kitchen_env() -> Any:
    return make_env(ENV_ID, **ENV_KWARGS)


def task_plan(variant: str, rng: np.random.Generator) -> list[str]:
    """The four objects one episode of `variant` works, in order: the complete order with some target tasks
    replaced by other objects (none in complete; in partial none for half the episodes, else one or two; in
    mixed one to three)."""
    if variant == "complete":
        return list(COMPLETE_ORDER)
    if variant == "partial":
        if rng.random() < 0.5:
            return list(COMPLETE_ORDER)
        replaced = int(rng.integers(1, 3))
    elif variant == "mixed":
        replaced = int(rng.integers(1, len(COMPLETE_ORDER)))
    else:
        raise ValueError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    plan = list(COMPLETE_ORDER)
    # Distinct other objects, as a demonstration works each object once.
    others = rng.permutation(list(OTHER_TASKS))
    places = rng.choice(len(plan), size=replaced, replace=False)
    for place, other in zip(places, others[:replaced], strict=True):
        plan[int(place)] = str(other)
    return plan


def run_episode(
    env: Any,
    tasks: list[str],
    seed: int,
    rng: np.random.Generator,
    *,
    noise: float = 0.0,
    wander_until: int | None = None,
    on_step: Callable[[int, KitchenController], None] | None = None,
) -> EpisodeRecord:
    """Script `tasks` from env.reset(seed=seed) with N(0, noise^2) action noise; once the script is over, reach for
    random hand positions until `wander_until` steps (None: stop when the script is over)."""
    obs, _ = env.reset(seed=seed)
    ik = FrankaIK(env)
    controller = KitchenController(ik, tasks)
    observations, actions, rewards, terms, truncs = [_copy_obs(obs)], [], [], [], []
    wander_target: np.ndarray | None = None
    wander_steps = 0
    while True:
        if not controller.finished:
            action = controller.act()
        else:
            if wander_until is None or len(actions) >= wander_until:
                break
            if (
                wander_target is None
                or wander_steps >= WANDER_STEPS
                or (np.linalg.norm(ik.ee_pos - wander_target) < WANDER_REACHED)
            ):
                wander_target, wander_steps = rng.uniform(WANDER_LOW, WANDER_HIGH), 0
            wander_steps += 1
            action = ik.action(wander_target, controller.rot0, FINGER_OPEN)
        if noise > 0:
            action = action + noise * rng.standard_normal(action.shape)
        action = np.clip(action, env.action_space.low, env.action_space.high)
        obs, reward, terminated, truncated, _ = env.step(action)
        controller.advance()
        if on_step is not None:
            on_step(len(actions), controller)
        observations.append(_copy_obs(obs))
        actions.append(action.astype(np.float32))
        rewards.append(float(reward))
        terms.append(bool(terminated))
        truncs.append(bool(truncated))
        if terminated or truncated:
            break
    if not (terms[-1] or truncs[-1]):
        truncs[-1] = True  # the script ended the episode early: a time-limit-like cut, not a terminal state
    return EpisodeRecord(
        observations=_stack(observations),
        actions=np.asarray(actions, dtype=np.float32),
        rewards=np.asarray(rewards),
        terminations=np.asarray(terms),
        truncations=np.asarray(truncs),
        seed=seed,
    )


def _copy_obs(obs: Any) -> Any:
    # The env hands back arrays it later overwrites: copy every leaf.
    if isinstance(obs, dict):
        return {k: _copy_obs(v) for k, v in obs.items()}
    return np.array(obs, dtype=np.float64)


def _stack(observations: list[Any]) -> Any:
    first = observations[0]
    if isinstance(first, dict):
        return {k: _stack([o[k] for o in observations]) for k in first}
    return np.asarray(observations, dtype=np.float64)


def generate_kitchen(
    out: str,
    *,
    variant: str = "complete",
    episodes: int = 100,
    noise: float = DEFAULT_NOISE,
    seed: int = 0,
    progress: bool = True,
) -> Path:
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if noise < 0:
        raise ValueError(f"noise must be >= 0, got {noise}")
    env = make_kitchen_env()
    rng = np.random.default_rng(seed)
    records: list[EpisodeRecord] = []
    for index in progress_bar(range(episodes), desc=f"kitchen {variant}", disable=not progress):
        tasks = task_plan(variant, rng)
        wander = None if tasks == list(COMPLETE_ORDER) else MIXED_EPISODE_STEPS
        records.append(
            run_episode(env, tasks, seed * 1_000_003 + index, rng, noise=noise, wander_until=wander)
        )
    env.close()
    returns = np.array([r.rewards.sum() for r in records])
    log.info(
        "kitchen %s: %d episodes, mean return %.2f, all four in %d",
        variant,
        len(records),
        returns.mean(),
        int((returns == 4).sum()),
    )
    return write_minari_dataset(
        out,
        default_id(variant),
        records,
        env_id=ENV_ID,
        env_kwargs=ENV_KWARGS,
        algorithm_name=f"scripted DLS-IK controller, {variant}, action noise {noise}",
        description=f"FrankaKitchen-v1 with the tasks microwave, kettle, light switch, slide cabinet; {variant} "
        "(D4RL-style split: partial and mixed replace target tasks by other objects in the complete order). "
        "Reward: target tasks completed at that step (return 0-4).",
        ref_min_score=0.0,
        ref_max_score=4.0,
    )
