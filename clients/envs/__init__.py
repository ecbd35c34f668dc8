"""Gymnasium environments of the paper's experiments, registered on import. They live on the client side (numpy
only), where every rollout runs: `irvs-sim`, the episode runner, and `trainer eval` as one more client.

    irvs/FourGoalRoom-v0   the didactic four-goal room (paper section 3.2)
    irvs/LeftmostGoal-v0   the left-most-goal navigation task in D dimensions (paper section 5.1)
    irvs/FrankaKitchen-v1  gymnasium-robotics' FrankaKitchen-v1 with seeded initial-state noise (`reset_noise`)
"""

from __future__ import annotations

import gymnasium as gym

FOUR_GOAL_ROOM = "irvs/FourGoalRoom-v0"
LEFTMOST_GOAL = "irvs/LeftmostGoal-v0"
KITCHEN = "irvs/FrankaKitchen-v1"


def register_envs() -> None:
    """Register every irvs environment with gymnasium (idempotent)."""
    if FOUR_GOAL_ROOM not in gym.registry:
        gym.register(
            id=FOUR_GOAL_ROOM,
            entry_point="clients.envs.four_goal_room:FourGoalRoomEnv",
            max_episode_steps=50,
        )
    if LEFTMOST_GOAL not in gym.registry:
        gym.register(
            id=LEFTMOST_GOAL,
            entry_point="clients.envs.leftmost_goal:LeftmostGoalEnv",
            max_episode_steps=5,
        )
    if KITCHEN not in gym.registry:
        gym.register(
            id=KITCHEN,
            entry_point="clients.envs.reset_noise:make_kitchen",
            max_episode_steps=280,
        )


def check_env_id(env_id: str) -> None:
    """Raise ValueError (one sentence, gymnasium's own reason in it) unless `env_id` names a registered
    environment, the irvs and gymnasium-robotics ones included; cheap enough to ask before anything connects."""
    register_envs()
    if not env_id.startswith("irvs/"):
        try:
            # gymnasium-robotics loads MuJoCo: only its own environments need it, never the irvs ones.
            import gymnasium_robotics

            gym.register_envs(gymnasium_robotics)
        except ImportError:
            pass
    try:
        gym.spec(env_id)
    except gym.error.Error as exc:
        reason = str(exc).strip().rstrip(".").replace("\n", " ")
        raise ValueError(
            f"unknown environment {env_id!r}: {reason}; pass --env with a registered gymnasium id such as "
            f"{FOUR_GOAL_ROOM} or {KITCHEN}"
        ) from None


def make_env(env_id: str, **kwargs: object) -> gym.Env:
    """gym.make with the irvs and gymnasium-robotics environments registered first; an unknown id is a
    ValueError."""
    check_env_id(env_id)
    return gym.make(env_id, **kwargs)


register_envs()
