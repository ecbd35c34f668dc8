"""A scripted FrankaKitchen-v1 controller: each task is a short list of phases (reach a pre-pose in front of the
handle site, reach the handle, then drive the object's joint along its own axis), and every phase's end-effector
target is computed from the live MuJoCo state, so the script follows the object as it moves. The arm is driven by
damped-least-squares IK (trainer.datagen.kitchen_ik) in the env's joint-velocity action space.

Tasks (D4RL's "complete" order is microwave, kettle, light switch, slide cabinet):
    microwave      fingers close round the vertical handle; the hand follows (and turns with) the door's arc
    kettle         fingers close round the handle bar (wrist turned 90 degrees); lift, carry to the back burner,
                   set down, let go
    light switch   closed fingers push the lever about its hinge
    slide cabinet  fingers straddle the vertical handle and slide it along the rail

Other objects (D4RL's partial and mixed demonstrations also work the burners and the hinge cabinet; these are
stand-ins, not scripted manipulations): the closed hand goes to the object, touches it and backs off.
    bottom burner  the lower-left burner knob
    top burner     the upper-left burner knob
    hinge cabinet  the right door's handle
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from trainer.datagen.kitchen_ik import FINGER_CLOSED, FINGER_OPEN, FrankaIK, rot_z

# The four tasks of D4RL's kitchen datasets, in the "complete" order.
COMPLETE_ORDER = ("microwave", "kettle", "light switch", "slide cabinet")
# Objects the partial and mixed data visit besides the target tasks, with the site the hand touches.
OTHER_TASKS = {"bottom burner": "knob2_site", "top burner": "knob4_site", "hinge cabinet": "hinge_site2"}
# Goal of the kettle's free joint position (x, y, z) in the env (OBS_ELEMENT_GOALS["kettle"][:3]).
KETTLE_GOAL_XYZ = np.array([-0.23, 0.75, 1.62])

# How far past the kettle's handle site the end-effector site goes, so the fingers close round the bar.
KETTLE_REACH = 0.02

Target = tuple[np.ndarray, np.ndarray, float]  # end-effector position, rotation matrix, finger opening


@dataclass
class Phase:
    name: str
    # Called every step: the end-effector target (position, rotation, finger) from the live state.
    target: Callable[[FrankaIK], Target]
    # Called every step after the action is applied: is the phase over?
    done: Callable[[FrankaIK], bool]
    # The phase ends after this many steps whatever `done` says (the script then moves on).
    max_steps: int = 40


def _reached(point: Callable[[FrankaIK], np.ndarray], tol: float) -> Callable[[FrankaIK], bool]:
    return lambda ik: bool(np.linalg.norm(ik.ee_pos - point(ik)) < tol)


class Frozen:
    """A point computed once, the first time a phase asks for it (e.g. 'where the handle was at the start')."""

    def __init__(self, fn: Callable[[FrankaIK], np.ndarray]) -> None:
        self.fn = fn
        self.value: np.ndarray | None = None

    def __call__(self, ik: FrankaIK) -> np.ndarray:
        if self.value is None:
            self.value = np.asarray(self.fn(ik), dtype=np.float64)
        return self.value


def _pose(
    point: Callable[[FrankaIK], np.ndarray], rot: np.ndarray, finger: float
) -> Callable[[FrankaIK], Target]:
    return lambda ik: (point(ik), rot, finger)


def _reach(
    name: str,
    point: Callable[[FrankaIK], np.ndarray],
    rot: np.ndarray,
    finger: float,
    tol: float,
    max_steps: int = 40,
) -> Phase:
    return Phase(name, _pose(point, rot, finger), _reached(point, tol), max_steps)


def _hinge_follow(
    joint: str,
    site: str,
    goal: float,
    rot0: np.ndarray,
    finger: float,
    step: float,
    max_steps: int,
    rotate_hand: bool,
    enough: float = 0.03,
) -> Phase:
    """Move the hand along the arc of a vertical hinge toward joint angle `goal`, `step` radians ahead of the
    joint at a time. The target is the door's `site` carried ahead along the arc, plus the hand's offset from the
    site when the phase began (turned with the door), so the hand stays on the handle rather than running ahead;
    optionally the hand turns with the door so the fingers stay square to the handle."""
    state: dict[str, object] = {}

    def target(ik: FrankaIK) -> Target:
        anchor, axis, q = ik.joint_anchor(joint)
        handle = ik.site_pos(site)
        if "q0" not in state:
            state["q0"], state["offset"] = q, ik.ee_pos - handle
        sign = float(np.sign(axis[2]))
        ahead = q + float(np.clip(goal - q, -step, step))
        turned = rot_z((ahead - float(state["q0"])) * sign)
        pos = anchor + rot_z((ahead - q) * sign) @ (handle - anchor) + turned @ state["offset"]
        return pos, (turned @ rot0) if rotate_hand else rot0, finger

    def done(ik: FrankaIK) -> bool:
        # Done once within `enough` of the goal, or past it.
        q = ik.joint_anchor(joint)[2]
        return bool((goal - q) * np.sign(goal - float(state.get("q0", q)) or 1.0) < enough)

    return Phase(f"{joint} to {goal}", target, done, max_steps)


def _slide_follow(
    joint: str,
    goal: float,
    rot0: np.ndarray,
    finger: float,
    step: float,
    max_steps: int,
    enough: float = 0.02,
) -> Phase:
    """Move the hand along a slide joint's axis toward `goal`, at most `step` metres ahead of the joint."""

    def target(ik: FrankaIK) -> Target:
        _, axis, q = ik.joint_anchor(joint)
        return ik.ee_pos + axis * float(np.clip(goal - q, -step, step)), rot0, finger

    def done(ik: FrankaIK) -> bool:
        return abs(goal - ik.joint_anchor(joint)[2]) < enough

    return Phase(f"{joint} to {goal}", target, done, max_steps)


def _back_off(
    rot: np.ndarray, finger: float, offset: np.ndarray, tol: float = 0.03, max_steps: int = 20
) -> Phase:
    point = Frozen(lambda ik: ik.ee_pos + offset)
    return _reach("back off", point, rot, finger, tol, max_steps)


def task_phases(task: str, rot0: np.ndarray) -> list[Phase]:
    """The phases of one task; `rot0` is the hand's orientation at reset (pointing forward, fingers level)."""
    back = np.array([0.0, -1.0, 0.0])
    if task == "microwave":
        handle = Frozen(lambda ik: ik.site_pos("microhandle_site"))
        return [
            _reach("before handle", lambda ik: handle(ik) + 0.12 * back, rot0, FINGER_OPEN, 0.03),
            _reach("at handle", handle, rot0, FINGER_OPEN, 0.015, max_steps=25),
            Phase("grip", _pose(handle, rot0, FINGER_CLOSED), lambda ik: False, max_steps=4),
            _hinge_follow(
                "microwave",
                "microhandle_site",
                -0.8,
                rot0,
                FINGER_CLOSED,
                0.3,
                40,
                rotate_hand=True,
                enough=0.25,
            ),
            Phase("release", lambda ik: (ik.ee_pos, ik.ee_rot, FINGER_OPEN), lambda ik: False, max_steps=3),
            Phase(
                "let go",
                lambda ik: (ik.ee_pos - 0.1 * ik.ee_rot[:, 2], ik.ee_rot, FINGER_OPEN),
                lambda ik: False,
                max_steps=6,
            ),
        ]
    if task == "kettle":
        # Turned -90 degrees about the hand's own approach axis (right-multiplied), so the fingers close
        # vertically round the horizontal bar; +90 would run joint 7 into its limit.
        grip = rot0 @ rot_z(-np.pi / 2)
        handle = Frozen(lambda ik: ik.site_pos("kettle_site"))
        # qpos 23:26 is the kettle free joint's position (OBS_ELEMENT_INDICES['kettle'][:3] in the env).
        body = Frozen(lambda ik: ik.data.qpos[23:26].copy())
        lift = np.array([0.0, 0.0, 0.1])

        def carried(ik: FrankaIK) -> np.ndarray:
            return handle(ik) + (KETTLE_GOAL_XYZ - body(ik)) + lift

        return [
            _reach("before handle", lambda ik: handle(ik) + 0.14 * back, grip, FINGER_OPEN, 0.012),
            _reach("at handle", lambda ik: handle(ik) - KETTLE_REACH * back, grip, FINGER_OPEN, 0.012),
            Phase(
                "grip",
                _pose(lambda ik: handle(ik) - KETTLE_REACH * back, grip, FINGER_CLOSED),
                lambda ik: False,
                max_steps=4,
            ),
            _reach("lift", lambda ik: handle(ik) + lift, grip, FINGER_CLOSED, 0.03),
            _reach("carry", carried, grip, FINGER_CLOSED, 0.02, max_steps=50),
            _reach("set down", lambda ik: carried(ik) - lift, grip, FINGER_CLOSED, 0.015, max_steps=10),
            Phase("release", lambda ik: (ik.ee_pos, grip, FINGER_OPEN), lambda ik: False, max_steps=4),
            # The bar slides deep into the hand while the kettle is carried: back well off before rising.
            _back_off(grip, FINGER_OPEN, 0.22 * back, tol=0.04),
        ]
    if task == "light switch":
        lever = Frozen(lambda ik: ik.site_pos("light_site"))
        side = np.array([0.06, 0.0, 0.0])
        return [
            _reach("before lever", lambda ik: lever(ik) + side + 0.1 * back, rot0, FINGER_CLOSED, 0.03),
            _reach("beside lever", lambda ik: lever(ik) + side, rot0, FINGER_CLOSED, 0.015),
            _hinge_follow(
                "light_switch", "light_site", -0.7, rot0, FINGER_CLOSED, 0.4, 30, rotate_hand=False
            ),
            _back_off(rot0, FINGER_CLOSED, 0.1 * back),
        ]
    if task == "slide cabinet":
        handle = Frozen(lambda ik: ik.site_pos("slide_site"))
        return [
            _reach("before handle", lambda ik: handle(ik) + 0.12 * back, rot0, FINGER_OPEN, 0.03),
            _reach("at handle", lambda ik: handle(ik) + 0.01 * back, rot0, FINGER_OPEN, 0.015),
            _slide_follow("slide_cabinet", 0.42, rot0, FINGER_OPEN, 0.1, 40, enough=0.1),
            _back_off(rot0, FINGER_OPEN, 0.1 * back),
        ]
    if task in OTHER_TASKS:
        site = OTHER_TASKS[task]
        spot = Frozen(lambda ik: ik.site_pos(site))
        return [
            _reach("before object", lambda ik: spot(ik) + 0.12 * back, rot0, FINGER_CLOSED, 0.04),
            _reach("touch", lambda ik: spot(ik) + 0.03 * back, rot0, FINGER_CLOSED, 0.02, max_steps=15),
            Phase("hold", _pose(lambda ik: spot(ik) + 0.03 * back, rot0, FINGER_CLOSED), lambda ik: False, 4),
            _back_off(rot0, FINGER_CLOSED, 0.12 * back),
        ]
    scripted = (*COMPLETE_ORDER, *OTHER_TASKS)
    raise ValueError(f"no script for task {task!r}; scripted tasks: {', '.join(scripted)}")


class KitchenController:
    """Runs the phases of a sequence of tasks, one action per env step."""

    def __init__(self, ik: FrankaIK, tasks: tuple[str, ...] | list[str] = COMPLETE_ORDER) -> None:
        self.ik = ik
        self.tasks = list(tasks)
        self.rot0 = ik.ee_rot
        self.phases: list[tuple[str, Phase]] = [
            (task, phase) for task in self.tasks for phase in task_phases(task, self.rot0)
        ]
        self.index = 0
        self.steps_in_phase = 0

    @property
    def finished(self) -> bool:
        return self.index >= len(self.phases)

    @property
    def current(self) -> str:
        if self.finished:
            return "done"
        task, phase = self.phases[self.index]
        return f"{task}: {phase.name}"

    def act(self) -> np.ndarray:
        """The action for this step (holds still once every phase is over)."""
        if self.finished:
            return self.ik.action(self.ik.ee_pos, self.ik.ee_rot, float(self.ik.data.qpos[7]))
        _, phase = self.phases[self.index]
        pos, rot, finger = phase.target(self.ik)
        return self.ik.action(pos, rot, finger)

    def advance(self) -> None:
        """Call after env.step: move to the next phase when this one is done or out of steps."""
        if self.finished:
            return
        _, phase = self.phases[self.index]
        self.steps_in_phase += 1
        if phase.done(self.ik) or self.steps_in_phase >= phase.max_steps:
            self.index += 1
            self.steps_in_phase = 0
