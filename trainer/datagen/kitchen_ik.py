"""Damped-least-squares Jacobian IK for the Franka arm of FrankaKitchen-v1, in the env's action space.

The env's action is a joint velocity in [-1, 1] (x 2 rad/s) that its position servos integrate over one step
(frame skip 40: 0.08 s). So a Cartesian end-effector twist v (toward a target pose) maps to an action by
dq = J^T (J J^T + lambda^2 I)^-1 v (J: the 6x7 site Jacobian of the arm joints), plus a null-space pull toward a
rest posture (the env's fixed reset posture, the same in every episode) and a gravity feed-forward, divided by
the action scale.

The IK reads a private copy of the state (`observe`: qpos and qvel copied in, then `mj_forward`), so what it
computes is a function of (qpos, qvel) alone: the env's own MjData holds positions from the last substep's start,
and nothing here depends on when or how often the IK was called before.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

# The end-effector site between the fingertips.
EE_SITE = "end_effector"
ARM_DOFS = 7
# Action units: the env multiplies actions by this (rad/s) before integrating them over one step.
ACTION_SCALE = 2.0
FINGER_OPEN = 0.04
FINGER_CLOSED = 0.0
# Joints closer than this (rad) to a limit count as at the limit.
LIMIT_MARGIN = 0.02


def rotvec_between(current: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The rotation vector (world frame) that turns rotation matrix `current` into `target`."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, (target @ current.T).ravel())
    if quat[0] < 0:  # the short way round
        quat = -quat
    sin_half = np.linalg.norm(quat[1:])
    if sin_half < 1e-9:
        return np.zeros(3)
    angle = 2.0 * np.arctan2(sin_half, quat[0])
    return quat[1:] / sin_half * angle


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_axis(axis: np.ndarray, angle: float) -> np.ndarray:
    """The rotation matrix of `angle` radians about the unit vector `axis` (Rodrigues)."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def _room(base: np.ndarray, extra: np.ndarray) -> float:
    """The largest a in [0, 1] with every |base + a * extra| <= 1 (base already within [-1, 1])."""
    room = 1.0
    for b, e in zip(base, extra, strict=True):
        if e > 1e-12:
            room = min(room, (1.0 - b) / e)
        elif e < -1e-12:
            room = min(room, (-1.0 - b) / e)
    return max(room, 0.0)


def clip_norm(vector: np.ndarray, limit: float) -> np.ndarray:
    norm = float(np.linalg.norm(vector))
    return vector if norm <= limit else vector * (limit / norm)


@dataclass
class IKConfig:
    # Proportional gains (1/s) from position and orientation error to the commanded twist.
    pos_gain: float = 10.0
    rot_gain: float = 5.0
    # Caps on the commanded linear (m/s) and angular (rad/s) speed of the end effector.
    max_speed: float = 1.0
    max_angular_speed: float = 2.0
    # Damping of the least-squares solve (larger: slower but steadier near singularities).
    damping: float = 0.05
    # Null-space gain toward the rest posture (1/s).
    posture_gain: float = 1.0


@dataclass
class FrankaIK:
    """IK for the arm of a FrankaKitchen-v1 env: `observe` the state, then ask for 9-D actions."""

    env: Any
    config: IKConfig = field(default_factory=IKConfig)

    def __post_init__(self) -> None:
        base = self.env.unwrapped
        self.model = base.model
        # The env's live data, read only by `observe`; everything else reads the private copy.
        self._live = base.data
        self.data = mujoco.MjData(self.model)
        self.dt = float(base.robot_env.dt)
        self.site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, EE_SITE)
        if self.site < 0:
            raise ValueError(f"the model has no site {EE_SITE!r}; is this FrankaKitchen-v1?")
        self._jacp = np.zeros((3, self.model.nv))
        self._jacr = np.zeros((3, self.model.nv))
        self._low = self.model.jnt_range[:ARM_DOFS, 0].copy()
        self._high = self.model.jnt_range[:ARM_DOFS, 1].copy()
        self._kp = self.model.actuator_gainprm[:ARM_DOFS, 0].copy()
        # The env's fixed reset state (before any reset noise): the rest posture and the nominal hand pose.
        self.nominal_qpos = np.array(base.robot_env.init_qpos, dtype=np.float64)
        margin = LIMIT_MARGIN * 3  # the reset has the shoulder a hair past its limit
        self.rest_posture = np.clip(self.nominal_qpos[:ARM_DOFS], self._low + margin, self._high - margin)
        self.observe(self.nominal_qpos, np.zeros(self.model.nv))
        self.nominal_ee_pos, self.nominal_ee_rot = self.ee_pos, self.ee_rot
        self.observe()

    def observe(self, qpos: np.ndarray | None = None, qvel: np.ndarray | None = None) -> None:
        """Load a state (default: the env's current one) into the private copy and compute its kinematics."""
        self.data.qpos[:] = self._live.qpos if qpos is None else qpos
        self.data.qvel[:] = self._live.qvel if qvel is None else qvel
        mujoco.mj_forward(self.model, self.data)

    @property
    def finger_opening(self) -> float:
        """Mean opening of the two fingers (m per finger: 0.04 open, 0 closed)."""
        return float(np.mean(self.data.qpos[ARM_DOFS : ARM_DOFS + 2]))

    def site_id(self, name: str) -> int:
        sid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, name)
        if sid < 0:
            raise ValueError(f"the model has no site {name!r}")
        return sid

    def site_pos(self, name: str) -> np.ndarray:
        return self.data.site_xpos[self.site_id(name)].copy()

    def joint_anchor(self, name: str) -> tuple[np.ndarray, np.ndarray, float]:
        """(anchor, axis, qpos) of a one-dof joint, world frame."""
        jid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise ValueError(f"the model has no joint {name!r}")
        return (
            self.data.xanchor[jid].copy(),
            self.data.xaxis[jid].copy(),
            float(self.data.qpos[self.model.jnt_qposadr[jid]]),
        )

    @property
    def ee_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.site].copy()

    @property
    def ee_rot(self) -> np.ndarray:
        return self.data.site_xmat[self.site].reshape(3, 3).copy()

    def action(self, target_pos: np.ndarray, target_rot: np.ndarray, finger: float) -> np.ndarray:
        """The action that moves the end effector toward (target_pos, target_rot) and the fingers toward `finger`
        (metres of each finger joint: 0.04 open, 0 closed)."""
        cfg = self.config
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site)
        jac = np.vstack([self._jacp[:, :ARM_DOFS], self._jacr[:, :ARM_DOFS]])
        twist = np.concatenate(
            [
                clip_norm(cfg.pos_gain * (target_pos - self.ee_pos), cfg.max_speed),
                clip_norm(cfg.rot_gain * rotvec_between(self.ee_rot, target_rot), cfg.max_angular_speed),
            ]
        )
        q = self.data.qpos[:ARM_DOFS]
        posture = cfg.posture_gain * (self.rest_posture - q)
        free = np.ones(ARM_DOFS, dtype=bool)
        # A joint at its limit that the solution pushes further out is taken out of the solve (its column
        # zeroed) and the rest re-solved, so the other joints make up the motion.
        for _ in range(ARM_DOFS):
            jac_free = jac * free
            gram = jac_free @ jac_free.T + cfg.damping**2 * np.eye(6)
            pinv = jac_free.T @ np.linalg.solve(gram, np.eye(6))
            task = pinv @ twist
            # Null-space posture term: it moves the elbow without moving the hand. The damped solve lets some of
            # it leak into the hand's motion (all of it when a joint at its limit leaves no null space): take
            # that part out again.
            rest = (np.eye(ARM_DOFS) - pinv @ jac_free) @ (posture * free)
            rest = rest - pinv @ (jac_free @ rest)
            dq = task + rest
            blocked = free & (
                ((q <= self._low + LIMIT_MARGIN) & (dq < 0)) | ((q >= self._high - LIMIT_MARGIN) & (dq > 0))
            )
            if not blocked.any():
                break
            free &= ~blocked
        # The servos are proportional (force = kp (ctrl - q)): without the feed-forward the arm sags under
        # gravity by bias/kp, about 0.02-0.03 rad at the shoulder, and small commands never move it.
        arm = (task * free + self.data.qfrc_bias[:ARM_DOFS] / self._kp / self.dt) / ACTION_SCALE
        peak = float(np.max(np.abs(arm)))
        if peak > 1.0:  # scale, not clip, so the hand keeps its direction
            arm = arm / peak
        # The posture only gets what the hand's motion leaves of the joints' speed range.
        arm = arm + _room(arm, rest * free / ACTION_SCALE) * (rest * free / ACTION_SCALE)
        fingers = (finger - self.data.qpos[ARM_DOFS : ARM_DOFS + 2]) / self.dt / ACTION_SCALE
        return np.concatenate([arm, np.clip(fingers, -1.0, 1.0)])
