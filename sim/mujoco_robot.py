"""The simulated robot: the MuJoCo task seen through the robot's own sensors.

`SimRobot` is a `uvta.training.policy.Controller`: `observe()` gives the wrist camera image
(the project's fisheye renderer drawing the simulated cup and hand poses, the same image path
the simulated robot demonstrations are recorded with), the raw VTPM token of the pads'
contacts, the measured wrist pose and joints; `execute()` commands waypoints one control
period (1/30 s) each. Every period is logged (commands, state, maps, image, cup, contacts)
so that a rollout can be written as a robot episode and scored.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from uvta.sim.fisheye_render import FisheyeIntrinsics, FisheyeRenderer
from uvta.sim.mujoco_task import CONTROL_HZ, Layout, TaskSim
from uvta.sim.mujoco_touch import Touch
from uvta.sim.scene import CUP_COLOURS, TABLE_COLOURS
from uvta.training.policy import Observation
from uvta.training.privileged import privileged_state, table_points

JPEG_QUALITY = 90


@dataclass
class StepLog:
    """One control period: what was commanded and what the robot then was and sensed."""

    t: float
    wrist_command: np.ndarray
    joint_command: np.ndarray
    wrist: np.ndarray
    joints: np.ndarray
    maps: dict[str, np.ndarray]
    token: np.ndarray
    cup: np.ndarray
    hand_on_cup: frozenset[str]  # names of hand geoms touching the cup
    cup_on_table: bool
    jpeg: bytes | None = None


@dataclass
class RolloutLog:
    """A whole rollout: its scene and every control period."""

    layout: Layout
    steps: list[StepLog] = field(default_factory=list)


@dataclass(frozen=True)
class _Look:
    """What the renderer asks of a scene cycle: colours and the container's place."""

    cup_bgr: tuple[int, int, int]
    table_bgr: tuple[int, int, int]
    target: np.ndarray


class _View:
    """The simulated world as FisheyeRenderer queries a Scene (time is ignored)."""

    glove = "robot"

    def __init__(self, robot: SimRobot) -> None:
        self._robot = robot

    def cycle(self, t: float) -> _Look:
        """Colours (the robot scene's own) and the bowl of the current layout."""
        bowl = self._robot.sim.layout.bowl_xy
        return _Look(CUP_COLOURS[0], TABLE_COLOURS[0], np.array([*bowl, 0.0]))

    def wrist_pose(self, t: float) -> np.ndarray:
        """The measured wrist pose."""
        return self._robot.sim.wrist_pose()

    def joints(self, t: float) -> np.ndarray:
        """The measured joints."""
        return self._robot.sim.joints()

    def cup_pose(self, t: float) -> np.ndarray:
        """The simulated cup's pose."""
        return self._robot.sim.cup_pose()


class SimRobot:
    """The Wave hand on its floating wrist in the MuJoCo task, with camera and touch."""

    def __init__(
        self, width: int = 640, height: int = 480, render: bool = True, seed: int = 0
    ) -> None:
        self.sim = TaskSim()
        self.touch = Touch(self.sim.model, self.sim.pad_geoms, seed)
        self.render = render
        self._renderer = FisheyeRenderer(_View(self), FisheyeIntrinsics.default(width, height))  # type: ignore[arg-type]
        self._geom_names = {
            int(g): self.sim.model.geom(int(g)).name or f"geom{int(g)}" for g in self.sim.hand_geoms
        }
        self.log = RolloutLog(self.sim.layout)

    def reset(self, layout: Layout, wrist: np.ndarray, joints: np.ndarray) -> None:
        """A new rollout in `layout`, the hand at rest at `wrist` with `joints`."""
        self.sim.reset(layout, wrist, joints)
        self.log = RolloutLog(layout)
        self._record(wrist, joints)

    def _record(self, wrist_command: np.ndarray, joint_command: np.ndarray) -> None:
        sim = self.sim
        maps = self.touch.maps(sim.data)
        on_cup, on_table = sim.cup_contacts()
        jpeg = None
        if self.render:
            image = self._renderer.render(sim.time)
            jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1]
            jpeg = jpeg.tobytes()
        self.log.steps.append(StepLog(
            sim.time, wrist_command.copy(), np.asarray(joint_command, float).copy(),
            sim.wrist_pose(), sim.joints(), maps, self.touch.token(maps), sim.cup_pose(),
            frozenset(self._geom_names[g] for g in on_cup), on_table, jpeg))  # fmt: skip

    @property
    def last(self) -> StepLog:
        """The latest logged control period."""
        return self.log.steps[-1]

    def step(
        self, wrist: np.ndarray, joints: np.ndarray, executed: np.ndarray | None = None
    ) -> None:
        """Command one waypoint, simulate one control period, log it.

        A log entry pairs the state measured at its time with the command issued then (the
        one the next period executes); the newest entry holds the last command until the
        next step, as a robot holds its last command. `executed`, when given, is the wrist
        pose actually sent (a perturbed demonstration: uvta.sim.command_noise) while `wrist`
        is logged as the command."""
        now = self.log.steps[-1]
        now.wrist_command = np.asarray(wrist, float).copy()
        now.joint_command = np.asarray(joints, float).copy()
        self.sim.step(wrist if executed is None else executed, joints)
        self._record(wrist, joints)

    # -- uvta.training.policy.Controller ------------------------------------------------------
    def observe(self) -> Observation:
        """Wrist image, raw tactile token, measured wrist pose and joints, now."""
        return self.observation_of(self.last)

    def observation_of(self, s: StepLog) -> Observation:
        """What the robot gave the policy at logged period `s`.

        The image is the logged JPEG decoded whole, as training decodes the recorded one."""
        if s.jpeg is not None:
            image = cv2.imdecode(np.frombuffer(s.jpeg, np.uint8), cv2.IMREAD_COLOR)
        else:
            image = self._renderer.render(self.sim.time)
        cup, bowl = table_points(self.sim.layout.cup_xy, self.sim.layout.bowl_xy)
        return Observation(image, s.token, s.wrist.copy(), s.joints.astype(np.float32),
                           privileged_state(s.wrist, cup, bowl))  # fmt: skip

    def execute(self, wrist_targets: np.ndarray, joint_targets: np.ndarray) -> None:
        """Move through the waypoints, one per control period (1/30 s)."""
        if len(wrist_targets) != len(joint_targets):
            raise ValueError("wrist and joint waypoints differ in number")
        for pose, q in zip(wrist_targets, joint_targets, strict=True):
            self.step(np.asarray(pose, float), np.asarray(q, float))


__all__ = ["CONTROL_HZ", "RolloutLog", "SimRobot", "StepLog"]
