"""The scripted demonstrator of the MuJoCo liquid-transfer task.

It plays the robot's teleoperator: it knows where the cup stands (as a person sees it), but
whether the cup is full it learns only by touch, as the policy must: it closes each finger
until its pad touches the cup and then squeezes a fixed amount further, lifts, holds still,
and compares the pads' reading with what they read before the lift (the same grip, the cup
still on the table). A clearly heavier reading means water: carry it to the bowl and pour;
otherwise put the cup back and let go.

Motion is planned in the cup's frame for the carrying phases (the grasp the hand actually
achieved, measured after the lift, maps cup poses to wrist poses), so a cup gripped a few
millimetres off still ends up over the bowl.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from uvta.hand import FINGER_JOINTS, FINGERS
from uvta.sim.command_noise import CommandNoise, NoiseInjector
from uvta.sim.mujoco_model import WRIST_T_PALM
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import BOWL_HEIGHT, CONTROL_HZ, CUP_HOME, Layout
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
TOUCH_N = 0.2  # a pad "touches" above this deformation force
LIFT = 0.10  # m
POUR_ANGLE = 1.9  # rad the cup tilts over the bowl
#: Token-sum rise (VTPM units) from before to after the lift above which the cup is full
#: (measured: empty cups read about -9, full ones 70 to 90).
FULL_RISE = 30.0
DURATION_S = 8.0


def _lerp_pose(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    s = float(np.clip(s, 0.0, 1.0))
    s = s * s * (3.0 - 2.0 * s)
    out = np.eye(4)
    out[:3, 3] = a[:3, 3] + (b[:3, 3] - a[:3, 3]) * s
    rots = Rotation.from_matrix(np.stack([a[:3, :3], b[:3, :3]]))
    out[:3, :3] = Slerp([0.0, 1.0], rots)(s).as_matrix()
    return out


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


def start_pose(layout: Layout) -> np.ndarray:
    """Where a rollout of `layout` starts: the nominal start moved by the layout's offset and
    turned by its yaw about world z (independent of where the cup stands)."""
    w = NOMINAL_START.copy()
    w[:3, :3] = Rotation.from_rotvec([0.0, 0.0, layout.start_yaw]).as_matrix() @ w[:3, :3]
    w[:3, 3] += layout.start_offset
    return w


@dataclass
class Decision:
    """What the demonstrator concluded from touch."""

    rise: float  # token-sum rise from the grip on the table to the lifted hold
    full: bool


class ScriptedController:
    """Commands one waypoint per control period for a SimRobot, from the start of a rollout."""

    def __init__(self, robot: SimRobot) -> None:
        self.robot = robot
        layout = robot.sim.layout
        self.layout = layout
        self.start = start_pose(layout)
        self.grasp = grasp_pose(layout.cup_xy)
        self.pre = self.grasp.copy()
        self.pre[:3, 3] += R_GRASP @ WRIST_T_PALM[:3, :3] @ np.array([-0.03, 0.0, -0.03])
        self.closure = np.zeros(5)
        self.touched = np.full(5, -1.0)
        self.grip_reading: list[float] = []
        self.hold_reading: list[float] = []
        self.decision: Decision | None = None
        self.wrist_t_cup: np.ndarray | None = None
        self._held: np.ndarray | None = None
        self.k = 0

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

    def command(self) -> tuple[np.ndarray, np.ndarray]:
        """The next waypoint (wrist pose, 22 joints) given the robot's state now."""
        t = self.k / CONTROL_HZ
        self.k += 1
        token_sum = float(self.robot.last.token.sum())
        if t < 1.0:
            return _lerp_pose(self.start, self.pre, t / 1.0), self._hand()
        if t < 1.6:
            return _lerp_pose(self.pre, self.grasp, (t - 1.0) / 0.5), self._hand()
        if t < 2.6:
            self._close()
            if t >= 2.3:
                self.grip_reading.append(token_sum)
            return self.grasp, self._hand()
        lifted = self.grasp.copy()
        lifted[2, 3] += LIFT
        if t < 3.3:
            return _lerp_pose(self.grasp, lifted, (t - 2.6) / 0.6), self._hand()
        if t < 4.0:
            if t >= 3.6:
                self.hold_reading.append(token_sum)
            return lifted, self._hand()
        if self.decision is None:
            rise = float(np.mean(self.hold_reading) - np.mean(self.grip_reading))
            self.decision = Decision(rise, rise > FULL_RISE)
            self.wrist_t_cup = (
                np.linalg.inv(self.robot.sim.wrist_pose()) @ self.robot.sim.cup_pose()
            )
        if self.decision.full:
            return self._pour(t, lifted), self._hand()
        return self._put_back(t, lifted)

    def _pour(self, t: float, lifted: np.ndarray) -> np.ndarray:
        assert self.wrist_t_cup is not None
        cup_t_wrist = np.linalg.inv(self.wrist_t_cup)
        held = lifted @ self.wrist_t_cup  # the cup as it hangs after the lift
        bx, by = self.layout.bowl_xy
        tilt = Rotation.from_rotvec([-POUR_ANGLE, 0.0, 0.0]).as_matrix()  # mouth towards +y
        axis = tilt[:, 2]
        mouth = np.array([bx, by, BOWL_HEIGHT + 0.08])
        poured = np.eye(4)
        poured[:3, :3] = tilt @ held[:3, :3]
        poured[:3, 3] = mouth - CUP_HEIGHT * axis
        carry = held.copy()
        carry[:3, 3] = [bx, by - 0.12, BOWL_HEIGHT + 0.06]
        if t < 5.2:
            cup = _lerp_pose(held, carry, (t - 4.0) / 1.2)
        elif t < 6.0:
            cup = _lerp_pose(carry, poured, (t - 5.2) / 0.8)
        elif t < 6.8:
            cup = poured
        else:
            cup = _lerp_pose(poured, carry, (t - 6.8) / 0.8)
        return cup @ cup_t_wrist

    def _put_back(self, t: float, lifted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        down = self.grasp.copy()
        down[2, 3] += 0.004
        if t < 4.8:
            return _lerp_pose(lifted, down, (t - 4.0) / 0.8), self._hand()
        if t < 5.5:
            s = min(1.0, (t - 4.8) / 0.5)
            if self._held is None:
                self._held = self.closure.copy()
            self.closure = self._held * (1.0 - s)
            return down, self._hand()
        away = self.pre.copy()
        away[2, 3] += 0.05
        return _lerp_pose(down, away, (t - 5.5) / 1.0), self._hand()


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
    robot.reset(layout, start_pose(layout), Q_OPEN)
    ctl = ScriptedController(robot)
    injector = NoiseInjector(noise, noise_seed) if noise is not None else None
    for k in range(round(duration_s * CONTROL_HZ)):
        wrist, q = ctl.command()
        executed = injector.perturb(wrist, k / CONTROL_HZ) if injector is not None else None
        robot.step(wrist, q, executed)
    return ctl


__all__ = [
    "DURATION_S",
    "Q_OPEN",
    "R_GRASP",
    "Decision",
    "ScriptedController",
    "grasp_pose",
    "run_scripted",
    "start_pose",
]  # fmt: skip
