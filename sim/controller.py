"""A simulated robot for closed-loop rollouts without hardware: a kinematic wrist and hand
that follow the policy's waypoints in the scripted robot scene, its wrist camera rendered from
their pose, and touch from the scene through the Wave tactile emulator and VTPM."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation
from uvta.sim.fisheye_render import FisheyeIntrinsics, FisheyeRenderer
from uvta.sim.scene import Scene, SceneConfig
from uvta.sim.wave_tactile import WaveTactileEmulator
from uvta.training.frames import JOINT_DIM
from uvta.training.policy import Observation
from uvta.training.vtpm import Vtpm

from uvta.hand import JOINT_LOWER, JOINT_UPPER


class _PosedScene:
    """The scene as the renderer sees it, with the robot's own wrist pose and joints.

    FisheyeRenderer draws from scene time only; this stands in for the Scene and answers
    its wrist and joint queries with the simulated robot's state (the cup follows the wrist
    while the scene's phase is carrying it), everything else from the scene."""

    def __init__(self, scene: Scene) -> None:
        self._scene = scene
        self.pose = np.eye(4)
        self.q = np.zeros(JOINT_DIM)

    def __getattr__(self, name: str) -> object:
        return getattr(self._scene, name)

    def wrist_pose(self, t: float) -> np.ndarray:
        """The robot's wrist pose (whatever the time)."""
        return self.pose

    def joints(self, t: float) -> np.ndarray:
        """The robot's joints (whatever the time)."""
        return self.q

    def cup_pose(self, t: float) -> np.ndarray:
        """The cup on the table, or in the robot's hand while the scene carries it."""
        if self._scene.carrying(t):
            return self.pose @ self._scene.cycle(t).wrist_t_cup
        return self._scene.cup_pose(t)


class SimulatedController:
    """A kinematic robot in the scripted robot scene: follows waypoints, renders, feels.

    The wrist and hand move to each waypoint at `rate_hz` (exactly, or with a first-order
    lag of time constant `lag_s`; joints stay within the hand's limits). The wrist camera
    view is rendered from the robot's own pose and joints. Touch is an approximation, not
    contact physics: the scene's contact forces at the nearest scene phase, the time in the
    current scene cycle whose scripted wrist position and joints are closest to the robot's,
    go through WaveTactileEmulator and VTPM to give the raw 20-D token. The scene clock
    advances with every waypoint and picks the cycle (cup full or empty)."""

    def __init__(
        self,
        scene: Scene | None = None,
        start_t: float = 0.0,
        rate_hz: float = 30.0,
        lag_s: float = 0.0,
        width: int = 640,
        height: int = 480,
        seed: int = 0,
    ) -> None:
        self.scene = scene or Scene(SceneConfig(fixed_layout=True))
        self.rate_hz, self.lag_s = rate_hz, lag_s
        self.t = start_t
        self.wrist_pose = self.scene.wrist_pose(start_t)
        self.joints = np.asarray(self.scene.joints(start_t), np.float64)
        self._posed = _PosedScene(self.scene)
        intr = FisheyeIntrinsics.default(width, height)
        self._renderer = FisheyeRenderer(self._posed, intr)  # type: ignore[arg-type]
        self._tactile = WaveTactileEmulator(seed)
        self._vtpm = Vtpm.default()
        self._phases: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.executed: list[int] = []  # waypoints received per execute() call
        self.trajectory: list[tuple[np.ndarray, np.ndarray]] = []  # (pose, joints) per step

    def _cycle_grid(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scene times, wrist positions and joints of the cycle containing t, at rate_hz."""
        cycle_s = self.scene.config.cycle_s
        k = int(t // cycle_s)
        if k not in self._phases:
            times = k * cycle_s + np.arange(0.0, cycle_s, 1.0 / self.rate_hz)
            pos = np.array([self.scene.wrist_pose(s)[:3, 3] for s in times])
            q = np.array([self.scene.joints(s) for s in times])
            self._phases[k] = (times, pos, q)
        return self._phases[k]

    def nearest_scene_time(self) -> float:
        """The scene time of this cycle whose scripted wrist and hand best match the robot's."""
        times, pos, q = self._cycle_grid(self.t)
        d = np.linalg.norm(pos - self.wrist_pose[:3, 3], axis=1) / 0.02
        d = d + np.linalg.norm(q - self.joints, axis=1) / 0.3
        return float(times[int(np.argmin(d))])

    def observe(self) -> Observation:
        """Render the wrist view and compute the raw tactile token for the current state."""
        ts = self.nearest_scene_time()
        self._posed.pose, self._posed.q = self.wrist_pose, self.joints
        image = self._renderer.render(ts)
        token = self._vtpm.taxels(self._tactile.maps(self.scene.contact_force(ts)))
        return Observation(image, token.astype(np.float32), self.wrist_pose.copy(),
                           self.joints.astype(np.float32))  # fmt: skip

    def execute(self, wrist_targets: np.ndarray, joint_targets: np.ndarray) -> None:
        """Move through the waypoints, one per control period."""
        if len(wrist_targets) != len(joint_targets):
            raise ValueError("wrist and joint waypoints differ in number")
        self.executed.append(len(wrist_targets))
        a = 1.0 if self.lag_s <= 0 else 1.0 - float(np.exp(-1.0 / (self.rate_hz * self.lag_s)))
        for pose, q in zip(wrist_targets, joint_targets, strict=True):
            new = np.eye(4)
            new[:3, 3] = self.wrist_pose[:3, 3] + a * (pose[:3, 3] - self.wrist_pose[:3, 3])
            r0 = self.wrist_pose[:3, :3]
            step = Rotation.from_matrix(r0.T @ pose[:3, :3]).as_rotvec() * a
            new[:3, :3] = r0 @ Rotation.from_rotvec(step).as_matrix()
            self.wrist_pose = new
            self.joints = np.clip(self.joints + a * (q - self.joints), JOINT_LOWER, JOINT_UPPER)
            self.t += 1.0 / self.rate_hz
            self.trajectory.append((new.copy(), self.joints.copy()))
