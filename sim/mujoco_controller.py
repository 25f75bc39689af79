"""The scripted demonstrator of the MuJoCo liquid-transfer task.

It plays the robot's teleoperator: it knows where the cup stands (as a person sees it), but
whether the cup is full it learns only by touch, as the policy must: it closes each finger
until its pad touches the cup and then squeezes a fixed amount further, lifts, holds still,
and compares the pads' reading with what they read before the lift (the same grip, the cup
still on the table). A clearly heavier reading means water: carry it to the bowl and pour;
otherwise put the cup back and let go.

It is a state machine on the simulator's state (`Phase`): each phase has a goal, each
command is one control period's step from the measured wrist towards it, and a phase ends
when the wrist has arrived (or stopped near its goal), never at a clock time. So a push off
the path (the demonstrations' DART noise, uvta.sim.command_noise) is answered by the command
the demonstrator gives for the pushed state, and what a policy learns from the recorded
actions is a function of what it can observe, not of when or where a demonstration began.

Goals are planned in the cup's frame for the carrying phases (the grasp the hand actually
achieved, measured after the lift, maps cup poses to wrist poses), so a cup gripped a few
millimetres off still ends up over the bowl.

No state the demonstrator turns back in is one it passes on the way there: an empty cup goes
back onto its place turned about its own axis (SET_DOWN_YAW), so the hand that lets it go,
and then rises above every start (AWAY_Z), is never where the grasp was; and it goes back
down in a lighter grip (PUT_BACK_SQUEEZE), so the pads read about half what they read on the
way up. A policy sees little of the past; where "an empty cup gripped just above the table,
lifting" and "... setting it down" were one state (the turn is all but invisible on a plain
table), it could only guess which came next, and a policy that guessed "setting it down" let
go of cups it had just gripped.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np
from scipy.spatial.transform import Rotation

from uvta.hand import FINGER_JOINTS, FINGERS
from uvta.sim.command_noise import CommandNoise, NoiseInjector
from uvta.sim.mujoco_model import WRIST_T_PALM
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import BOWL_HEIGHT, CONTROL_HZ, CUP_HOME, START_JITTER, Layout
from uvta.sim.scene import CUP_HEIGHT

#: Wrist orientation of the side grasp: fingers along world +x, palm facing world +y,
#: thumb up (the human scene's grasp).
R_GRASP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
#: Where the cup's axis passes through the hand (palm frame, at the cup's mid-height).
CUP_IN_PALM = np.array([0.055, 0.0, 0.085])
Q_OPEN = np.array([0.3, -0.35, 0.0, 0.0, 0.1, 0.1, 0.0, 0.1, 0.05, 0.1, 0.0, 0.1, 0.05,
                   0.1, 0.0, 0.1, 0.05, 0.0, 0.1, 0.0, 0.1, 0.05])  # fmt: skip
Q_WRAP = np.array([1.0, 0.0, 0.8, 0.0, 1.0, 1.5, 0.0, 1.5, 1.2, 1.5, 0.0, 1.5, 1.2,
                   1.5, 0.0, 1.5, 1.2, 0.2, 1.5, 0.0, 1.5, 1.2])  # fmt: skip
CLOSE_RATE = 1.0 / 25.0  # closure per control period while a finger seeks the cup
SQUEEZE = 0.12  # closure added after first touch
#: Closure past first touch that an empty cup goes back down in (a light cup needs little):
#: the pads then read about 560 where the lift read about 1,300 (VTPM token sums, measured).
PUT_BACK_SQUEEZE = 0.02
RELAX_S = 0.3  # the grip eases to it over this long, high above the table
TOUCH_N = 0.2  # a pad "touches" above this deformation force
LIFT = 0.10  # m
POUR_ANGLE = 1.9  # rad the cup tilts over the bowl
SET_DOWN_YAW = 0.6  # rad an empty cup is turned about its axis as it goes back down
SET_DOWN_Z = 0.004  # m: the cup's base this high over the table (the table stops it)
#: Token-sum rise (VTPM units) from before to after the lift above which the cup is full
#: (measured over 60 demonstrations, half of them pushed: empty cups read 4 to 21, full ones
#: 59 to 88; the quick lift leaves an empty cup's grip a little firmer than on the table).
FULL_RISE = 40.0
DURATION_S = 8.0


def grasp_pose(cup_xy: np.ndarray) -> np.ndarray:
    """The wrist pose that puts a cup standing at cup_xy at CUP_IN_PALM."""
    w = np.eye(4)
    w[:3, :3] = R_GRASP
    mid = np.array([cup_xy[0], cup_xy[1], CUP_HEIGHT / 2])
    w[:3, 3] = mid - R_GRASP @ WRIST_T_PALM[:3, :3] @ CUP_IN_PALM
    return w


#: The nominal start: back from and above the grasp of a cup at its home, hand open; far
#: enough that no start of the jitter (uvta.sim.mujoco_task.START_JITTER) touches a cup
#: anywhere in its own (CUP_JITTER): the hand is at least 7 cm behind and above the grasp.
NOMINAL_START = grasp_pose(CUP_HOME)
NOMINAL_START[:3, 3] += [-0.10, -0.16, 0.10]
#: How high the hand retires once it has put an empty cup back: above every start, so the
#: pose it rests in at the end is one the reach never passes (a policy that sees only the
#: present cannot tell "done" from "about to start" where the two share a pose).
AWAY_Z = NOMINAL_START[2, 3] + START_JITTER[2] + 0.04


def start_pose(layout: Layout) -> np.ndarray:
    """Where a rollout of `layout` starts: the nominal start moved by the layout's offset and
    turned by its yaw about world z (independent of where the cup stands)."""
    w = NOMINAL_START.copy()
    w[:3, :3] = Rotation.from_rotvec([0.0, 0.0, layout.start_yaw]).as_matrix() @ w[:3, :3]
    w[:3, 3] += layout.start_offset
    return w


def start_episode(robot: SimRobot, layout: Layout) -> None:
    """Reset `robot` to `layout` with the wrist at its start pose and the hand open: where
    every demonstration and every rollout begins."""
    robot.reset(layout, start_pose(layout), Q_OPEN)


@dataclass
class Decision:
    """What the demonstrator concluded from touch."""

    rise: float  # token-sum rise from the grip on the table to the lifted hold
    full: bool


class Phase(Enum):
    """The demonstrator's steps, in order (the two endings after WEIGH)."""

    REACH = "reach"  # to the pre-grasp, back from and below the grasp
    APPROACH = "approach"  # along the hand to the grasp
    CLOSE = "close"  # fingers close until they touch, then squeeze
    LIFT = "lift"
    WEIGH = "weigh"  # hold still while touch is read
    CARRY = "carry"  # full: the cup to beside the bowl
    TILT = "tilt"  # full: tip it over the bowl
    POUR = "pour"  # full: hold it tipped
    UNTILT = "untilt"  # full: back upright beside the bowl
    LOWER = "lower"  # empty: the cup back onto its place, turned about its axis
    RELEASE = "release"  # empty: open the hand
    AWAY = "away"  # empty: the open hand up above every start


@dataclass(frozen=True)
class Motion:
    """How fast a feedback phase moves and when it has arrived."""

    speed: float  # m/s at most
    turn: float  # rad/s at most
    arrive_m: float
    arrive_rad: float
    timeout_s: float


#: Motion phases: the command is one control period's step from the measured pose towards the
#: phase's goal, at most `speed` and `turn` (the arm's soft tracking lags, so the wrist moves
#: about 55-80% of that), so wherever the wrist is pushed the next command heads for the goal
#: from there (DART needs exactly this). A phase that has not arrived by its timeout moves on.
MOTIONS = {
    # The reach covers the whole way left within its speed limit, up to its last period: a
    # reach that slowed near the pre-grasp let trained policies stop it 15-20 mm high (README).
    Phase.REACH: Motion(0.35, 1.5, 0.004, np.radians(1.5), 2.0),
    Phase.APPROACH: Motion(0.15, 0.8, 0.002, np.radians(1.0), 1.5),
    # The lift is quick: the wrist rises about 87 of its 100 mm in the 8 periods a policy
    # executes of one chunk (53 mm at 0.35 m/s). A policy cannot see how high it has lifted
    # (the held cup stays where it was in the wrist camera's view, the horizon too), so one
    # that replans half-way up reads "lifted" and holds there, then carries the cup to the
    # bowl 4-6 cm too low and knocks it out of the hand on the bowl's rim.
    Phase.LIFT: Motion(0.6, 0.8, 0.003, np.radians(1.5), 1.5),
    Phase.CARRY: Motion(0.45, 1.5, 0.005, np.radians(2.0), 2.0),
    Phase.TILT: Motion(0.45, 4.0, 0.006, np.radians(3.0), 1.5),
    Phase.UNTILT: Motion(0.45, 4.0, 0.006, np.radians(3.0), 1.5),
    Phase.LOWER: Motion(0.25, 1.5, 0.002, np.radians(1.5), 1.5),
    Phase.AWAY: Motion(0.25, 0.8, 0.003, np.radians(1.5), 2.0),
}
GAIN = 1.0  # of the remaining way per period, within the speed limits
REST_M, REST_RAD = 0.0005, np.radians(0.2)  # per control period: the wrist has stopped
STALL_M, STALL_RAD = 0.025, np.radians(15.0)  # ... this near its goal: as near as it gets
CLOSE_S, WEIGH_S, POUR_S, RELEASE_S = 1.0, 0.7, 0.8, 0.5
#: The phase after each motion phase that ends on arrival (UNTILT and AWAY end the episode).
FOLLOWING = {Phase.REACH: Phase.APPROACH, Phase.APPROACH: Phase.CLOSE, Phase.LIFT: Phase.WEIGH,
             Phase.CARRY: Phase.TILT, Phase.TILT: Phase.POUR,
             Phase.LOWER: Phase.RELEASE}  # fmt: skip


def step_towards(current: np.ndarray, goal: np.ndarray, motion: Motion) -> np.ndarray:
    """The pose one control period from `current` towards `goal` (both 4 x 4, world).

    Position and turn cover the same share of the way left (the smaller of what the speed
    and the turn limit allow), so the wrist arrives in both at once and every period of a
    motion turns, not only its first few: a start turned 20 degrees is corrected all along
    the reach, and a policy sees that correction in every frame of it."""
    dt = 1.0 / CONTROL_HZ
    out = np.eye(4)
    d = goal[:3, 3] - current[:3, 3]
    dist = float(np.linalg.norm(d))
    rel = Rotation.from_matrix(goal[:3, :3] @ current[:3, :3].T).as_rotvec()
    angle = float(np.linalg.norm(rel))
    share = GAIN
    if dist > 1e-9:
        share = min(share, motion.speed * dt / dist)
    if angle > 1e-9:
        share = min(share, motion.turn * dt / angle)
    out[:3, 3] = current[:3, 3] + share * d
    out[:3, :3] = Rotation.from_rotvec(share * rel).as_matrix() @ current[:3, :3]
    return out


def arrived(current: np.ndarray, goal: np.ndarray, motion: Motion, last: np.ndarray) -> bool:
    """Whether the wrist is within the motion's tolerances of `goal`, or has stopped near it
    (given the measured pose one period ago): a load on the arm's soft tracking holds it a
    little short, a full cup by about 14 mm, and the table stops a cup set down."""
    dist = float(np.linalg.norm(goal[:3, 3] - current[:3, 3]))
    rel = float(Rotation.from_matrix(goal[:3, :3] @ current[:3, :3].T).magnitude())
    if dist < motion.arrive_m and rel < motion.arrive_rad:
        return True
    moved = float(np.linalg.norm(current[:3, 3] - last[:3, 3]))
    turned = float(Rotation.from_matrix(current[:3, :3] @ last[:3, :3].T).magnitude())
    return dist < STALL_M and rel < STALL_RAD and moved < REST_M and turned < REST_RAD


class ScriptedController:
    """Commands one waypoint per control period for a SimRobot, from the start of a rollout.

    Closed-loop on the simulator's state: each phase ends when the wrist (or the cup it
    holds) has arrived, or the fingers have closed, or a hold has lasted, never at a clock
    time; and each wrist command is computed from the measured pose."""

    def __init__(self, robot: SimRobot) -> None:
        self.robot = robot
        layout = robot.sim.layout
        self.layout = layout
        self.grasp = grasp_pose(layout.cup_xy)
        self.pre = self.grasp.copy()
        self.pre[:3, 3] += R_GRASP @ WRIST_T_PALM[:3, :3] @ np.array([-0.03, 0.0, -0.03])
        self.lifted = self.grasp.copy()
        self.lifted[2, 3] += LIFT
        self.closure = np.zeros(5)
        self.touched = np.full(5, -1.0)
        self.grip_reading: list[float] = []
        self.hold_reading: list[float] = []
        self.decision: Decision | None = None
        self._held: np.ndarray | None = None
        self.phase = Phase.REACH
        self.phase_k = 0  # control periods spent in the current phase
        self._last = robot.sim.wrist_pose()  # the measured pose one period ago
        #: The wrist goal of each motion phase; those after the lift are added at the decision.
        self.goals = {Phase.REACH: self.pre, Phase.APPROACH: self.grasp, Phase.LIFT: self.lifted}

    def _hand(self) -> np.ndarray:
        q = Q_OPEN.copy()
        for f, idx in enumerate(FINGER_JOINTS):
            i = list(idx)
            q[i] = Q_OPEN[i] + self.closure[f] * (Q_WRAP[i] - Q_OPEN[i])
        return q

    def _close(self) -> None:
        presses = self.robot.touch.presses(self.robot.sim.data)
        for f, name in enumerate(FINGERS):
            if self.touched[f] < 0 and presses[name][:, 2].sum() > TOUCH_N:
                self.touched[f] = self.closure[f]
            limit = 1.0 if self.touched[f] < 0 else min(1.0, self.touched[f] + SQUEEZE)
            self.closure[f] = min(limit, self.closure[f] + CLOSE_RATE)

    def _next(self, phase: Phase) -> None:
        self.phase, self.phase_k = phase, 0

    def _held_goals(self, wrist_t_cup: np.ndarray) -> dict[Phase, np.ndarray]:
        """Wrist goals after the decision, from cup poses through the grasp measured then: the
        pour (beside the bowl, the cup tipped over it) and the put-back (the cup on its place,
        turned about its axis; then the open hand straight up above every start)."""
        held = self.lifted @ wrist_t_cup  # the cup as it hangs after the lift
        turn = Rotation.from_rotvec([0.0, 0.0, SET_DOWN_YAW]).as_matrix()
        set_down = held.copy()
        set_down[:3, :3] = turn @ held[:3, :3]
        set_down[2, 3] = SET_DOWN_Z
        bx, by = self.layout.bowl_xy
        tilt = Rotation.from_rotvec([-POUR_ANGLE, 0.0, 0.0]).as_matrix()  # mouth towards +y
        poured = np.eye(4)
        poured[:3, :3] = tilt @ held[:3, :3]
        poured[:3, 3] = np.array([bx, by, BOWL_HEIGHT + 0.08]) - CUP_HEIGHT * tilt[:, 2]
        carry = held.copy()
        carry[:3, 3] = [bx, by - 0.12, BOWL_HEIGHT + 0.06]
        cup_t_wrist = np.linalg.inv(wrist_t_cup)
        down = set_down @ cup_t_wrist
        away = down.copy()
        away[2, 3] = AWAY_Z
        return {Phase.CARRY: carry @ cup_t_wrist, Phase.TILT: poured @ cup_t_wrist,
                Phase.UNTILT: carry @ cup_t_wrist, Phase.LOWER: down,
                Phase.AWAY: away}  # fmt: skip

    def command(self) -> tuple[np.ndarray, np.ndarray]:
        """The next waypoint (wrist pose, 22 joints) given the robot's state now."""
        self.phase_k += 1
        held_s = self.phase_k / CONTROL_HZ
        now = self.robot.sim.wrist_pose()
        last, self._last = self._last, now
        token_sum = float(self.robot.last.token.sum())
        if self.phase is Phase.CLOSE:
            self._close()
            if held_s > CLOSE_S - 0.3:
                self.grip_reading.append(token_sum)
            if held_s >= CLOSE_S:
                self._next(Phase.LIFT)
            return step_towards(now, self.grasp, MOTIONS[Phase.APPROACH]), self._hand()
        if self.phase is Phase.WEIGH:
            if held_s > 0.3:
                self.hold_reading.append(token_sum)
            if held_s >= WEIGH_S:
                self._decide(now)
            return step_towards(now, self.lifted, MOTIONS[Phase.LIFT]), self._hand()
        if self.phase is Phase.POUR:
            if held_s >= POUR_S:
                self._next(Phase.UNTILT)
            return step_towards(now, self.goals[Phase.TILT], MOTIONS[Phase.TILT]), self._hand()
        if self.phase is Phase.LOWER:
            touched = self.touched >= 0  # a finger that never touched keeps its closure
            loose = np.where(touched, self.touched + PUT_BACK_SQUEEZE, self.closure)
            ease = (SQUEEZE - PUT_BACK_SQUEEZE) / (RELAX_S * CONTROL_HZ)
            self.closure = np.maximum(np.minimum(self.closure, loose), self.closure - ease)
        if self.phase is Phase.RELEASE:
            if self._held is None:
                self._held = self.closure.copy()
            self.closure = self._held * max(0.0, 1.0 - held_s / RELEASE_S)
            if held_s >= RELEASE_S:
                self._next(Phase.AWAY)
            return step_towards(now, self.goals[Phase.LOWER], MOTIONS[Phase.LOWER]), self._hand()
        motion, goal = MOTIONS[self.phase], self.goals[self.phase]
        done = arrived(now, goal, motion, last) or held_s >= motion.timeout_s
        if done and self.phase in FOLLOWING:
            self._next(FOLLOWING[self.phase])
        return step_towards(now, goal, motion), self._hand()

    def _decide(self, now: np.ndarray) -> None:
        rise = float(np.mean(self.hold_reading) - np.mean(self.grip_reading))
        self.decision = Decision(rise, rise > FULL_RISE)
        wrist_t_cup = np.linalg.inv(now) @ self.robot.sim.cup_pose()  # the grasp achieved
        self.goals |= self._held_goals(wrist_t_cup)
        self._next(Phase.CARRY if self.decision.full else Phase.LOWER)


def run_scripted(
    robot: SimRobot,
    layout: Layout,
    duration_s: float = DURATION_S,
    noise: CommandNoise | None = None,
    noise_seed: int = 0,
) -> ScriptedController:
    """Reset `robot` to `layout` and play one scripted demonstration of `duration_s`; with
    `noise`, the executed wrist is perturbed (DART) while the demonstrator's command is
    logged."""
    start_episode(robot, layout)
    ctl = ScriptedController(robot)
    injector = NoiseInjector(noise, noise_seed) if noise is not None else None
    dt = 1.0 / CONTROL_HZ
    for _ in range(round(duration_s * CONTROL_HZ)):
        wrist, q = ctl.command()
        executed = None
        if injector is not None:  # timed from the phase's start (phase_k counts this period)
            executed = injector.nudge(wrist, ctl.phase.value, ctl.phase_k * dt, dt)
        robot.step(wrist, q, executed)
    return ctl


__all__ = [
    "DURATION_S",
    "Q_OPEN",
    "R_GRASP",
    "Decision",
    "Motion",
    "Phase",
    "ScriptedController",
    "grasp_pose",
    "run_scripted",
    "start_pose",
]  # fmt: skip
