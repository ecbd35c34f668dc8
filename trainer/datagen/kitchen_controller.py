"""A Markov scripted FrankaKitchen-v1 controller: the action is a function of the current MuJoCo state (qpos, qvel:
what the observation shows) and of the episode's task plan, nothing else. No step counters, no targets frozen when
a phase begins, no memory between steps, so a policy that sees only the observation can clone it.

Every step the controller
    1. takes the current task: the first task of the plan whose object is not done yet (each object's "done" is a
       threshold on its own joint, past the env's own 0.3 bonus distance);
    2. if the task before it is done and the hand is still inside that object's clearance zone, leaves it: open the
       fingers, then back off along the approach line (how far back follows the finger opening);
    3. else works the current task (after the last task: goes to the nominal hand pose and holds there).

Working a task is a blend of reach, grip and drive that follows the state continuously rather than switching:
    reach  the target is a pre-pose in front of the grip point while the hand is off the approach line (or turned
           away from the grip orientation) and slides in to the grip point as the hand lines up;
    grip   the fingers close as the hand arrives at the grip point (they open again if it leaves it);
    drive  once the finger opening shows the fingers closed round the handle, the target runs ahead of the object
           along its own joint (an arc about a hinge, a line along a slide; the kettle: lift, carry, set down).
The grip point, the approach line and the hand orientation are fixed in the object's frame and computed from its
joint each step (on a bar handle along a hinge's axis the grip point is the bar's point at the hand's height, so
only an offset across the bar counts as off the line); the hand's base orientation is the nominal reset pose's
(a constant, not the noisy reset's).
The arm is driven by damped-least-squares IK (trainer.datagen.kitchen_ik) in the env's joint-velocity actions.

Tasks (D4RL's "complete" order is microwave, kettle, light switch, slide cabinet):
    microwave      fingers round the vertical handle bar, at the hand's height within 6 cm of its middle; the
                   hand follows the door's arc
    kettle         fingers round the handle bar (wrist turned 90 degrees); lift, carry to the back burner, set down
    light switch   closed fingers push the lever about its hinge
    slide cabinet  fingers straddle the vertical handle and slide it along the rail
Other objects (D4RL's partial and mixed demonstrations also work the burners and the hinge cabinet), worked so that
their joints record it:
    bottom burner  fingers round the lower-left knob's bar; the wrist turns the knob to -0.7 rad (done past -0.5)
    top burner     the same on the upper-left knob
    hinge cabinet  fingers round the right door's handle; the door opens to 0.6 rad (done past 0.4)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trainer.datagen.kitchen_ik import (
    FINGER_CLOSED,
    FINGER_OPEN,
    FrankaIK,
    clip_norm,
    rot_axis,
    rot_z,
    rotvec_between,
)

# The four tasks of D4RL's kitchen datasets, in the "complete" order.
COMPLETE_ORDER = ("microwave", "kettle", "light switch", "slide cabinet")
# Objects the partial and mixed data work besides the target tasks.
OTHER_TASKS = ("bottom burner", "top burner", "hinge cabinet")
# Goal of the kettle's free joint position (x, y, z) in the env (OBS_ELEMENT_GOALS["kettle"][:3]).
KETTLE_GOAL_XYZ = np.array([-0.23, 0.75, 1.62])
# qpos of the kettle's free joint position (OBS_ELEMENT_INDICES["kettle"][:3]).
KETTLE_QPOS = slice(23, 26)
# Height of the handle bar's axis (the kettle_site) over the kettle's base.
KETTLE_HANDLE_HEIGHT = 0.259

# Every handle is approached from the robot's side: along +y into the kitchen.
INTO = np.array([0.0, 1.0, 0.0])


def smoothstep(x: float, low: float, high: float) -> float:
    """0 below `low`, 1 above `high`, a smooth cubic between: the blends that replace phase switches."""
    t = min(max((x - low) / (high - low), 0.0), 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True)
class Command:
    """One step's end-effector target and the name of what the controller is doing (for diagnostics)."""

    phase: str
    pos: np.ndarray
    rot: np.ndarray
    finger: float


def funnel(
    ik: FrankaIK, grip: np.ndarray, into: np.ndarray, rot: np.ndarray, standoff: float, engaged: float = 0.0
) -> np.ndarray:
    """The reach target: `standoff` in front of `grip` (against `into`) while the hand is off the approach line or
    turned away from `rot`, sliding in to `grip` as the hand lines up. `engaged` (0..1: the hand already works
    the object) switches the standoff off, as an object in the hand may hang off the line."""
    offset = ik.ee_pos - grip
    lateral = float(np.linalg.norm(offset - (offset @ into) * into))
    turn = float(np.linalg.norm(rotvec_between(ik.ee_rot, rot)))
    out = max(smoothstep(lateral, 0.004, 0.025), smoothstep(turn, 0.05, 0.2)) * (1.0 - engaged)
    return grip - into * (standoff * out)


def holding(ik: FrankaIK, held_opening: float, band: float = 0.012) -> float:
    """1 once the finger opening shows the fingers closed round a handle `2 * held_opening` thick, else 0 (over a
    band no wider than the gap the open fingers leave round the handle: the kettle's bar leaves them 7 mm)."""
    band = min(band, (FINGER_OPEN - held_opening) * 0.6)
    return 1.0 - smoothstep(ik.finger_opening, held_opening + band / 3, held_opening + band)


def closing(
    ik: FrankaIK,
    grip: np.ndarray,
    held_opening: float | None = None,
    slack: float = 0.0,
    hold_slack: float = 0.03,
) -> float:
    """How far the fingers should be closed (0 open .. 1 closed): closed once the hand is at the grip point (within
    `slack`). Fingers clamped round the handle (`held_opening`) stay closed `hold_slack` further: the hysteresis
    of a grip, kept in the finger opening."""
    if held_opening is not None:
        slack += hold_slack * holding(ik, held_opening, band=0.008)
    return 1.0 - smoothstep(float(np.linalg.norm(ik.ee_pos - grip)) - slack, 0.008, 0.025)


def backing_off(ik: FrankaIK, held_opening: float) -> float:
    """0 while the fingers are still round the handle, 1 once they are open: how far a leave backs off."""
    gap = FINGER_OPEN - held_opening
    return smoothstep(ik.finger_opening, held_opening + 0.3 * gap, held_opening + 0.8 * gap)


def _label(task: str, drive: float, close: float) -> str:
    return f"{task}: " + ("drive" if drive > 0.5 else "grip" if close > 0.5 else "reach")


class Task:
    """One object: its progress along its own joint, when it counts as done, its clearance zone, and the commands
    that work it and leave it."""

    name: str
    # Progress (the object's joint, signed to grow toward the goal) at which the object counts as done, and the
    # further progress a hand still working it drives it to before letting go: past `done_at`, so an object
    # that springs back a little once let go still counts as done (no chatter at the threshold).
    done_at: float
    release_at: float
    release_give: float = 0.0
    # The hand is inside the object's clearance zone this close (m) to `landmark`.
    clearance: float = 0.1

    def progress(self, ik: FrankaIK) -> float:
        raise NotImplementedError

    def landmark(self, ik: FrankaIK) -> np.ndarray:
        raise NotImplementedError

    def engaged(self, ik: FrankaIK) -> float:
        """0..1: how much the hand holds (or pushes) the object."""
        raise NotImplementedError

    def work(self, ik: FrankaIK) -> Command:
        raise NotImplementedError

    def back_off(self, ik: FrankaIK) -> Command:
        raise NotImplementedError

    def done(self, ik: FrankaIK) -> bool:
        return bool(self.progress(ik) >= self.done_at)

    def near(self, ik: FrankaIK) -> bool:
        return bool(np.linalg.norm(ik.ee_pos - self.landmark(ik)) < self.clearance)

    def opened(self, ik: FrankaIK) -> float:
        """0..1: how far the fingers have let go of the object (0 for objects pushed with a closed hand)."""
        return 0.0

    def leave(self, ik: FrankaIK) -> Command:
        """After done: a hand still working the object drives it on to `release_at`, then lets go and backs off.
        The release point moves back by `release_give` as the fingers open, so an object that springs back while
        they open does not send the hand back to work (the hysteresis is in the finger opening)."""
        release = self.release_at - self.release_give * self.opened(ik)
        if self.progress(ik) < release and self.engaged(ik) > 0.5:
            command = self.work(ik)
            return Command(f"{self.name}: finish", command.pos, command.rot, command.finger)
        return self.back_off(ik)


@dataclass(frozen=True)
class HingeDoor(Task):
    """A door on a vertical hinge with a vertical handle bar (microwave, hinge cabinet): grip the bar, carry it
    along the door's arc toward `goal`, optionally turning the hand with the door."""

    name: str
    joint: str
    site: str
    goal: float
    done_at: float
    release_at: float
    rot0: np.ndarray
    held_opening: float = 0.022
    # The grip point is this far in front of the handle site (the bar's axis).
    depth: float = 0.0
    step: float = 0.3  # rad the target runs ahead of the door
    # Turn the hand with the door (else it keeps `rot0`, and the bar bears on a finger as the door turns).
    turn_hand: bool = True
    # How far the bar may slide out toward the fingertips before the hand lets go and grips it again.
    hold_slack: float = 0.03
    release_give: float = 0.05
    standoff: float = 0.12
    clearance: float = 0.1
    # The handle bar runs along the hinge's axis: the grip point is the point of the bar at the hand's height,
    # within this far (m) of the handle site, so a hand above or below the site is on the approach line already
    # (0: the site itself).
    bar_reach: float = 0.0

    def opened(self, ik: FrankaIK) -> float:
        return backing_off(ik, self.held_opening)

    def _frame(self, ik: FrankaIK) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray]:
        anchor, axis, q = ik.joint_anchor(self.joint)
        turn = rot_axis(axis, q)
        grip = ik.site_pos(self.site) - turn @ INTO * self.depth
        along = float(np.clip((ik.ee_pos - grip) @ axis, -self.bar_reach, self.bar_reach))
        return anchor, axis, q, turn, grip + axis * along

    def progress(self, ik: FrankaIK) -> float:
        return ik.joint_anchor(self.joint)[2] * float(np.sign(self.goal))

    def landmark(self, ik: FrankaIK) -> np.ndarray:
        return ik.site_pos(self.site)

    def _into(self, turn: np.ndarray) -> np.ndarray:
        # The approach line: the door's normal when the hand turns with the door, else straight in from the
        # robot (along the door's normal the hand would run out of the arm's reach as the door opens).
        return turn @ INTO if self.turn_hand else INTO

    def _hand_rot(self, turn: np.ndarray) -> np.ndarray:
        return turn @ self.rot0 if self.turn_hand else self.rot0

    def engaged(self, ik: FrankaIK) -> float:
        grip = self._frame(ik)[4]
        return closing(ik, grip, self.held_opening, hold_slack=self.hold_slack) * holding(
            ik, self.held_opening
        )

    def work(self, ik: FrankaIK) -> Command:
        anchor, axis, q, turn, grip = self._frame(ik)
        close = closing(ik, grip, self.held_opening, hold_slack=self.hold_slack)
        drive = close * holding(ik, self.held_opening)
        rot = self._hand_rot(turn)
        reach = funnel(ik, grip, self._into(turn), rot, self.standoff, drive)
        ahead = rot_axis(axis, float(np.clip(self.goal - q, -self.step, self.step)) * drive)
        pos = anchor + ahead @ (reach - anchor)
        rot = ahead @ rot if self.turn_hand else rot
        return Command(_label(self.name, drive, close), pos, rot, FINGER_OPEN * (1.0 - close))

    def back_off(self, ik: FrankaIK) -> Command:
        _, _, _, turn, grip = self._frame(ik)
        pos = grip - self._into(turn) * (0.15 * backing_off(ik, self.held_opening))
        return Command(f"{self.name}: leave", pos, self._hand_rot(turn), FINGER_OPEN)


@dataclass(frozen=True)
class Kettle(Task):
    """Grip the kettle's handle bar (wrist turned 90 degrees), lift it, carry it over the back burner, set it down."""

    rot0: np.ndarray
    name: str = "kettle"
    # Progress 1: set down at the goal (the base within 4 cm of it and resting); let go at once.
    done_at: float = 1.0
    release_at: float = 1.0
    # The grip point is this far in front of the bar's axis: the bar deep between the fingers, clear of the palm.
    depth: float = 0.02
    lift: float = 0.1
    # How far (m) the carry's target runs ahead of the handle: slow enough that the kettle does not swing.
    carry_step: float = 0.05
    # The bar's radius (3.2 cm): the finger opening once closed round it.
    held_opening: float = 0.032
    standoff: float = 0.14
    clearance: float = 0.18

    def turned(self, fraction: float = 1.0) -> np.ndarray:
        """The grip orientation (`fraction` 1) or part way back to `rot0` (0): turned -90 degrees about the hand's
        own approach axis (right-multiplied), so the fingers close vertically round the horizontal bar; +90 would
        run joint 7 into its limit."""
        return self.rot0 @ rot_z(-np.pi / 2 * fraction)

    def progress(self, ik: FrankaIK) -> float:
        kettle = ik.data.qpos[KETTLE_QPOS]
        placed = (
            np.linalg.norm(kettle[:2] - KETTLE_GOAL_XYZ[:2]) < 0.04 and kettle[2] < KETTLE_GOAL_XYZ[2] + 0.01
        )
        return float(placed)

    def landmark(self, ik: FrankaIK) -> np.ndarray:
        return ik.site_pos("kettle_site")

    def _grip(self, ik: FrankaIK) -> np.ndarray:
        return ik.site_pos("kettle_site") - INTO * self.depth

    def engaged(self, ik: FrankaIK) -> float:
        return closing(ik, self._grip(ik), self.held_opening) * holding(ik, self.held_opening)

    def work(self, ik: FrankaIK) -> Command:
        grip = self._grip(ik)
        close = closing(ik, grip, self.held_opening)
        drive = close * holding(ik, self.held_opening)
        # The carry steers the handle (the kettle swings about it in the hand; its base would swing the other
        # way) to where it is when the kettle stands at its goal.
        handle = ik.site_pos("kettle_site")
        goal = KETTLE_GOAL_XYZ + np.array([0.0, 0.0, KETTLE_HANDLE_HEIGHT])
        to_goal = goal[:2] - handle[:2]
        far = float(np.linalg.norm(to_goal))
        # Lifted while away from the goal, lowered over it; moved sideways once lifted (or when nearly there).
        height = goal[2] + self.lift * smoothstep(far, 0.02, 0.06)
        sideways = max(smoothstep(handle[2] - goal[2], 0.03, 0.07), 1.0 - smoothstep(far, 0.03, 0.08))
        move = np.concatenate(
            [clip_norm(to_goal, self.carry_step) * sideways, [np.clip(height - handle[2], -0.05, 0.05)]]
        )
        pos = funnel(ik, grip, INTO, self.turned(), self.standoff, drive) + move * drive
        return Command(_label(self.name, drive, close), pos, self.turned(), FINGER_OPEN * (1.0 - close))

    def back_off(self, ik: FrankaIK) -> Command:
        grip = self._grip(ik)
        # The bar sits deep in the hand after the carry: back well off before rising, turning the wrist back
        # once the fingers are clear of the bar.
        pos = grip - INTO * (0.24 * backing_off(ik, self.held_opening))
        clear = smoothstep(float(np.linalg.norm(ik.ee_pos - grip)), 0.08, 0.16)
        return Command(f"{self.name}: leave", pos, self.turned(1.0 - clear), FINGER_OPEN)


@dataclass(frozen=True)
class LightSwitch(Task):
    """Closed fingers beside the lever push it about its hinge."""

    rot0: np.ndarray
    name: str = "light switch"
    # Past the lever's limit (-0.7), so the push keeps its lead to the end; its spring creeps it back slowly.
    goal: float = -1.0
    done_at: float = 0.55
    release_at: float = 0.65
    # Where the hand pushes from, in the lever's frame (beside its tip, on the side it turns away from).
    side: tuple[float, float, float] = (0.06, 0.0, 0.0)
    step: float = 0.4
    standoff: float = 0.1
    clearance: float = 0.1

    def progress(self, ik: FrankaIK) -> float:
        return -ik.joint_anchor("light_switch")[2]

    def landmark(self, ik: FrankaIK) -> np.ndarray:
        return ik.site_pos("light_site")

    def _push_point(self, ik: FrankaIK) -> np.ndarray:
        _, axis, q = ik.joint_anchor("light_switch")
        return ik.site_pos("light_site") + rot_axis(axis, q) @ np.array(self.side)

    def engaged(self, ik: FrankaIK) -> float:
        # The lever's friction holds the hand back from the push point while it pushes: a wider zone.
        return closing(ik, self._push_point(ik), slack=0.03)

    def work(self, ik: FrankaIK) -> Command:
        anchor, axis, q = ik.joint_anchor("light_switch")
        push = self._push_point(ik)
        drive = self.engaged(ik)
        ahead = rot_axis(axis, float(np.clip(self.goal - q, -self.step, self.step)) * drive)
        pos = anchor + ahead @ (funnel(ik, push, INTO, self.rot0, self.standoff, drive) - anchor)
        return Command(_label(self.name, drive, 0.0), pos, self.rot0, FINGER_CLOSED)

    def back_off(self, ik: FrankaIK) -> Command:
        return Command(f"{self.name}: leave", self._push_point(ik) - INTO * 0.15, self.rot0, FINGER_CLOSED)


@dataclass(frozen=True)
class SlideCabinet(Task):
    """Open fingers straddle the vertical handle and slide it along the rail."""

    rot0: np.ndarray
    name: str = "slide cabinet"
    # Past the rail's end (0.44), so the slide keeps its lead to the end.
    goal: float = 0.5
    done_at: float = 0.3
    release_at: float = 0.38
    step: float = 0.1
    standoff: float = 0.12
    clearance: float = 0.1

    def progress(self, ik: FrankaIK) -> float:
        return ik.joint_anchor("slide_cabinet")[2]

    def landmark(self, ik: FrankaIK) -> np.ndarray:
        return ik.site_pos("slide_site")

    def _grip(self, ik: FrankaIK) -> np.ndarray:
        return ik.site_pos("slide_site") - INTO * 0.01

    def engaged(self, ik: FrankaIK) -> float:
        # The rail's friction holds the handle back from the hand while it slides: a wider zone.
        return closing(ik, self._grip(ik), slack=0.03)

    def work(self, ik: FrankaIK) -> Command:
        _, axis, q = ik.joint_anchor("slide_cabinet")
        drive = self.engaged(ik)
        pos = funnel(ik, self._grip(ik), INTO, self.rot0, self.standoff, drive) + axis * (
            float(np.clip(self.goal - q, -self.step, self.step)) * drive
        )
        return Command(_label(self.name, drive, 0.0), pos, self.rot0, FINGER_OPEN)

    def back_off(self, ik: FrankaIK) -> Command:
        return Command(f"{self.name}: leave", self._grip(ik) - INTO * 0.15, self.rot0, FINGER_OPEN)


@dataclass(frozen=True)
class Knob(Task):
    """Fingers round a burner knob's bar; the wrist turns with the knob about its axis toward `goal`."""

    name: str
    joint: str
    site: str
    rot0: np.ndarray
    # Far enough that the twist keeps its lead; the knob springs back a little once let go.
    goal: float = -1.2
    done_at: float = 0.5
    release_at: float = 0.75
    # The finger opening once closed round the bar (2.8 cm wide, with the finger pads' give).
    held_opening: float = 0.017
    # The grip point is this far in front of the bar's centre: the fingertips clear of the knob's base disc.
    depth: float = 0.03
    step: float = 0.3
    release_give: float = 0.15
    standoff: float = 0.12
    clearance: float = 0.08

    def opened(self, ik: FrankaIK) -> float:
        return backing_off(ik, self.held_opening)

    def progress(self, ik: FrankaIK) -> float:
        return -ik.joint_anchor(self.joint)[2]

    def landmark(self, ik: FrankaIK) -> np.ndarray:
        return ik.site_pos(self.site)

    def _grip(self, ik: FrankaIK) -> np.ndarray:
        return ik.site_pos(self.site) - INTO * self.depth

    def engaged(self, ik: FrankaIK) -> float:
        return closing(ik, self._grip(ik), self.held_opening) * holding(ik, self.held_opening)

    def work(self, ik: FrankaIK) -> Command:
        _, axis, q = ik.joint_anchor(self.joint)
        rot = rot_axis(axis, q) @ self.rot0
        grip = self._grip(ik)
        close = closing(ik, grip, self.held_opening)
        drive = close * holding(ik, self.held_opening)
        ahead = rot_axis(axis, float(np.clip(self.goal - q, -self.step, self.step)) * drive)
        pos = funnel(ik, grip, INTO, rot, self.standoff, drive)
        return Command(_label(self.name, drive, close), pos, ahead @ rot, FINGER_OPEN * (1.0 - close))

    def back_off(self, ik: FrankaIK) -> Command:
        _, axis, q = ik.joint_anchor(self.joint)
        opened = self.opened(ik)
        pos = self._grip(ik) - INTO * (0.12 * opened)
        # The wrist keeps the twist's lead until the fingers are open, so the knob does not spring back in them.
        lead = float(np.clip(self.goal - q, -self.step, self.step)) * (1.0 - opened)
        return Command(f"{self.name}: leave", pos, rot_axis(axis, q + lead) @ self.rot0, FINGER_OPEN)


def make_task(task: str, rot0: np.ndarray) -> Task:
    """The scripted task `task`; `rot0` is the hand's nominal orientation (pointing forward, fingers level)."""
    if task == "microwave":
        # The hand keeps its orientation: turning with the door runs the arm out of reach past -0.5 rad.
        return HingeDoor(
            "microwave",
            "microwave",
            "microhandle_site",
            -0.85,
            0.5,
            0.6,
            rot0,
            step=0.15,
            turn_hand=False,
            # The bar is 26 cm long between its two posts: 6 cm either side of the site leaves the fingers clear.
            bar_reach=0.06,
        )
    if task == "kettle":
        return Kettle(rot0)
    if task == "light switch":
        return LightSwitch(rot0)
    if task == "slide cabinet":
        return SlideCabinet(rot0)
    if task == "bottom burner":
        return Knob("bottom burner", "knob_Joint_2", "knob2_site", rot0)
    if task == "top burner":
        return Knob("top burner", "knob_Joint_4", "knob4_site", rot0)
    if task == "hinge cabinet":
        return HingeDoor("hinge cabinet", "right_hinge_cabinet", "hinge_site2", 0.8, 0.4, 0.55, rot0)
    scripted = (*COMPLETE_ORDER, *OTHER_TASKS)
    raise ValueError(f"no script for task {task!r}; scripted tasks: {', '.join(scripted)}")


class KitchenController:
    """The action for the state the IK observes, given the episode's task plan; holds no other state."""

    def __init__(self, ik: FrankaIK, tasks: tuple[str, ...] | list[str] = COMPLETE_ORDER) -> None:
        self.ik = ik
        self.tasks = list(tasks)
        self.plan = [make_task(task, ik.nominal_ee_rot) for task in self.tasks]

    def _current(self) -> int:
        return next((i for i, task in enumerate(self.plan) if not task.done(self.ik)), len(self.plan))

    def command(self) -> Command:
        """What to do in the observed state (call `ik.observe` first)."""
        index = self._current()
        if index > 0 and self.plan[index - 1].near(self.ik):
            return self.plan[index - 1].leave(self.ik)
        if index < len(self.plan):
            return self.plan[index].work(self.ik)
        return Command("home", self.ik.nominal_ee_pos, self.ik.nominal_ee_rot, FINGER_OPEN)

    @property
    def finished(self) -> bool:
        """Every object of the plan done and the hand clear of the last (in the observed state)."""
        return self._current() == len(self.plan) and not (self.plan and self.plan[-1].near(self.ik))

    def act(self, qpos: np.ndarray | None = None, qvel: np.ndarray | None = None) -> np.ndarray:
        """The noise-free action in state (qpos, qvel) (default: the env's current state)."""
        self.ik.observe(qpos, qvel)
        command = self.command()
        return self.ik.action(command.pos, command.rot, command.finger)
