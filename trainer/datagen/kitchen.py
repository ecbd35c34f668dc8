"""FrankaKitchen-v1 datasets made the way D4RL's three kitchen datasets are split, from the Markov scripted
controller (trainer.datagen.kitchen_controller: the action is a function of the current state and the episode's
task plan) with Gaussian action noise instead of human teleoperation.

Every episode starts from a seeded perturbation of the env's fixed reset state (clients.envs.reset_noise: robot
joints up to 0.05 rad, kettle and slide cabinet up to 5 mm), so no two episodes are alike.

The env is made with the four D4RL target tasks (microwave, kettle, light switch, slide cabinet), so the reward is
the number of target tasks completed at that step (each counts once) and an episode's return is 0-4.

Like D4RL's demonstrations, every episode works four objects one after another, and the target tasks it does come
in the complete order; in partial and mixed some of the four are other objects (the burner knobs, the hinge
cabinet, worked so that their joints record it: kitchen_controller.OTHER_TASKS). So episodes share prefixes and
part ways where one goes on to the next target task and another to some other object, as D4RL's do:

    complete   every episode runs the four tasks in the complete order
    partial    half the episodes run the four in order; in the rest one or two of the four (at random places in
               the order) are replaced by another object
    mixed      one to three of the four are replaced by another object: never all four, though every target task
               follows its predecessor somewhere in the data (a policy must stitch to do all four)

Every episode runs until the env ends it: all four target tasks done, or its 280-step limit (where evaluation
episodes end too); a plan that is over before then holds the hand at the nominal reset pose. Reference scores are
D4RL's: 0 and 4.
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
from trainer.datagen.kitchen_ik import FrankaIK
from trainer.datagen.minari_writer import EpisodeRecord, write_minari_dataset
from trainer.datagen.variants import KITCHEN_ID_VERSION, KITCHEN_NOISE, KITCHEN_VARIANTS

log = logging.getLogger(__name__)

ENV_ID = "irvs/FrankaKitchen-v1"
# Seeded initial-state noise (clients.envs.reset_noise): every episode starts from its own perturbed state, and
# evaluation, which makes the env from the dataset's kwargs, draws its starts the same way.
ENV_KWARGS: dict[str, Any] = {
    "tasks_to_complete": list(COMPLETE_ORDER),
    "reset_noise": dict(DEFAULT_RESET_NOISE),
}
VARIANTS = KITCHEN_VARIANTS
DEFAULT_NOISE = KITCHEN_NOISE


def default_id(variant: str) -> str:
    return f"irvs/kitchen/{variant}-v{KITCHEN_ID_VERSION}"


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
    to_limit: bool = False,
    on_step: Callable[[int, KitchenController], None] | None = None,
) -> EpisodeRecord:
    """Script `tasks` from env.reset(seed=seed) with N(0, noise^2) action noise until the env ends the episode (all
    target tasks done, or its step limit) or, unless `to_limit`, until the plan is over (every object done, the
    hand clear of the last). `on_step(step, controller)` is called before each step's action is taken."""
    obs, _ = env.reset(seed=seed)
    controller = KitchenController(FrankaIK(env), tasks)
    observations, actions, rewards, terms, truncs = [_copy_obs(obs)], [], [], [], []
    while True:
        action = controller.act()
        if not to_limit and controller.finished:
            break
        if on_step is not None:
            on_step(len(actions), controller)
        if noise > 0:
            action = action + noise * rng.standard_normal(action.shape)
        action = np.clip(action, env.action_space.low, env.action_space.high)
        obs, reward, terminated, truncated, _ = env.step(action)
        observations.append(_copy_obs(obs))
        actions.append(action.astype(np.float32))
        rewards.append(float(reward))
        terms.append(bool(terminated))
        truncs.append(bool(truncated))
        if terminated or truncated:
            break
    if actions and not (terms[-1] or truncs[-1]):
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
        records.append(run_episode(env, tasks, seed * 1_000_003 + index, rng, noise=noise, to_limit=True))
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
        algorithm_name=f"Markov scripted DLS-IK controller, {variant}, action noise {noise}",
        description=f"FrankaKitchen-v1 with the tasks microwave, kettle, light switch, slide cabinet; {variant} "
        "(D4RL-style split: partial and mixed replace target tasks by other objects in the complete order; the "
        "demonstrator's action is a function of the current state and the episode's task plan). "
        "Reward: target tasks completed at that step (return 0-4).",
        ref_min_score=0.0,
        ref_max_score=4.0,
    )
