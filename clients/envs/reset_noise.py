"""Seeded initial-state noise for FrankaKitchen-v1, whose own reset is deterministic.

FrankaKitchen-v1 always resets to the same joint configuration; its `robot_noise_ratio` and `object_noise_ratio`
only perturb observations (uniform noise scaled by the per-joint `pos_noise_amp` of the robot's config). With a
near-deterministic policy, 50 evaluation episodes are then 50 copies of one. `KitchenResetNoise` perturbs the
initial *state* the same way the env perturbs its observations: every joint position moves by
ratio * pos_noise_amp * U(-1, 1), with the robot ratio on the nine robot joints and the object ratio on the
kitchen's hinge and slide joints and the kettle's position (its orientation is left alone). The draw comes from
the env's own generator, so `reset(seed=s)` gives the same start for the same s.

`irvs/FrankaKitchen-v1` (registered by clients.envs) is FrankaKitchen-v1 with this wrapper inside its time limit:
`make_env("irvs/FrankaKitchen-v1", tasks_to_complete=[...], reset_noise={"robot": 0.5, "object": 1.0})`. The
datasets record the setting in their env kwargs, so evaluation draws its starts from the data's distribution.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

# Defaults: the robot joints move by up to 0.05 rad (half their pos_noise_amp of 0.1), the kettle and the sliding
# and hinged objects by up to their amp (kettle and slide cabinet 5 mm, microwave door 0.005 rad). Measured over 50
# seeded episodes of the scripted controller: at these ratios it completes all four tasks in 98%; at robot 1.0,
# object 2.0 in 82%, at 1.0 / 4.0 in 86% (the kettle and the slide cabinet run out of the 280 steps).
DEFAULT_RESET_NOISE: dict[str, float] = {"robot": 0.5, "object": 1.0}
ROBOT_JOINTS = 9
# qpos of the kettle's free joint: x, y, z, then a quaternion (never perturbed).
KETTLE_POS = slice(23, 26)


class KitchenResetNoise(gym.Wrapper):
    def __init__(self, env: gym.Env, robot: float = 0.5, object: float = 1.0) -> None:  # noqa: A002
        super().__init__(env)
        if robot < 0 or object < 0:
            raise ValueError(f"reset noise ratios must be >= 0, got robot {robot}, object {object}")
        self.robot_ratio = float(robot)
        self.object_ratio = float(object)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        obs, info = self.env.reset(seed=seed, options=options)
        kitchen = self.env.unwrapped
        robot = kitchen.robot_env
        amp = np.asarray(robot.robot_pos_noise_amp, dtype=float)
        qpos = np.array(kitchen.data.qpos, dtype=float)
        rng = robot.np_random
        scale = np.zeros_like(qpos)
        scale[:ROBOT_JOINTS] = self.robot_ratio * amp[:ROBOT_JOINTS]
        scale[ROBOT_JOINTS : KETTLE_POS.start] = self.object_ratio * amp[ROBOT_JOINTS : KETTLE_POS.start]
        scale[KETTLE_POS] = self.object_ratio * amp[KETTLE_POS]
        qpos = qpos + scale * rng.uniform(-1.0, 1.0, size=qpos.shape)
        low, high = robot.model.jnt_range[:, 0], robot.model.jnt_range[:, 1]
        limited = robot.model.jnt_limited.astype(bool)
        for joint in np.flatnonzero(limited):
            adr = int(robot.model.jnt_qposadr[joint])
            if robot.model.jnt_type[joint] in (2, 3):  # slide, hinge: one qpos each
                qpos[adr] = np.clip(qpos[adr], low[joint], high[joint])
        robot.set_state(qpos, np.zeros_like(np.asarray(kitchen.data.qvel)))
        robot_obs = robot._get_obs()
        return kitchen._get_obs(robot_obs), info


def make_kitchen(reset_noise: dict[str, float] | None = None, **kwargs: Any) -> gym.Env:
    """The entry point of irvs/FrankaKitchen-v1: a KitchenEnv (kwargs as FrankaKitchen-v1's) in KitchenResetNoise
    (reset_noise None: DEFAULT_RESET_NOISE; {"robot": 0, "object": 0}: FrankaKitchen-v1's own fixed reset)."""
    # MuJoCo (through gymnasium-robotics) loads when a kitchen is made, not when the irvs environments register.
    from gymnasium_robotics.envs.franka_kitchen import KitchenEnv

    ratios = dict(DEFAULT_RESET_NOISE if reset_noise is None else reset_noise)
    unknown = sorted(set(ratios) - {"robot", "object"})
    if unknown:
        raise ValueError(f"unknown reset_noise key(s) {', '.join(unknown)}; known: object, robot")
    return KitchenResetNoise(KitchenEnv(**kwargs), **ratios)
