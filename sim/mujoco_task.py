"""The liquid-transfer task in MuJoCo: the Wave hand on a floating wrist, a table, an opaque
cup whose contents set its mass, and the bowl it is poured into.

The wrist is a free body welded to a mocap body: the policy's actions are wrist poses (the
paper's end-effector targets), so the mocap body is the commanded pose and the soft weld is
the arm's Cartesian tracking, which lags, yields to contact and never passes through the
table. An arm model would add its own IK and joint limits to every rollout without changing
what is evaluated (the North arm's vendor description is not in the project). The hand's
links are gravity compensated, as the arm's controller would do.

World frame as everywhere in the project: z up, the table top at z = 0. The cup's frame is
its base centre with z along its axis.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from uvta.hand import FINGERS, JOINT_NAMES
from uvta.sim.mujoco_model import default_hand, hand_actuators, hand_bodies, pad_geom_name
from uvta.sim.scene import CUP_HEIGHT, CUP_RADIUS

CONTROL_HZ = 30  # the policy's rate; one control period = SUBSTEPS physics steps
SUBSTEPS = 16
TIMESTEP = 1.0 / (CONTROL_HZ * SUBSTEPS)
BOWL_RADIUS, BOWL_HEIGHT = 0.07, 0.06  # as the fisheye renderer draws the container
CUP_EMPTY_KG = 0.08
WATER_KG = 0.30  # a full cup holds 0.3 l
CUP_HOME = np.array([0.35, 0.0])
BOWL_AT = np.array([0.35, 0.25])
CUP_JITTER = 0.05  # the cup stands anywhere within +-5 cm of its home in x and y
#: The wrist starts within these of its nominal start (x, y, z in m; yaw about world z in
#: rad), drawn independently of the cup: where the cup is relative to the hand differs in
#: every scene, so only the camera can tell the policy where to reach.
START_JITTER = np.array([0.05, 0.05, 0.03])
START_YAW = np.radians(20.0)


@dataclass(frozen=True)
class Layout:
    """One randomised scene: where the cup stands, whether it holds water, where the wrist
    starts (offset from its nominal start and yaw about world z)."""

    cup_xy: np.ndarray
    bowl_xy: np.ndarray
    full: bool
    start_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    start_yaw: float = 0.0

    @classmethod
    def sample(cls, seed: int) -> Layout:
        """The scene of `seed`: cup within +-5 cm of its home, full or empty at even odds, the
        wrist within +-5 cm (x, y), +-3 cm (z) and +-20 degrees of yaw of its nominal start."""
        rng = np.random.default_rng([seed, 20])
        cup = CUP_HOME + rng.uniform(-CUP_JITTER, CUP_JITTER, 2)
        full = bool(rng.random() < 0.5)
        start = np.random.default_rng([seed, 21])  # its own stream: cups stay where they were
        offset = start.uniform(-START_JITTER, START_JITTER)
        yaw = float(start.uniform(-START_YAW, START_YAW))
        return cls(cup, BOWL_AT.copy(), full, offset, yaw)

    @property
    def cup_kg(self) -> float:
        """The cup's mass with its contents."""
        return CUP_EMPTY_KG + (WATER_KG if self.full else 0.0)


def task_xml() -> str:
    """MJCF of the whole task (hand generated from the project's URDF)."""
    hand = default_hand()
    obj = 'contype="1" conaffinity="3"'
    return f"""<mujoco model="uvta_liquid_transfer">
<compiler angle="radian" autolimits="true"/>
<option timestep="{TIMESTEP:.9g}" integrator="implicitfast" cone="elliptic" impratio="10"/>
<worldbody>
<light pos="0.3 0 1.5" dir="0 0 -1"/>
<geom name="table" type="plane" size="1 1 0.01" {obj} friction="0.8 0.01 0.001"/>
<body name="bowl" pos="{BOWL_AT[0]} {BOWL_AT[1]} 0">
<geom name="bowl" type="cylinder" pos="0 0 {BOWL_HEIGHT / 2}" size="{BOWL_RADIUS} {BOWL_HEIGHT / 2}"
 {obj} rgba="0.16 0.43 0.67 1"/>
</body>
<body name="cup" pos="{CUP_HOME[0]} {CUP_HOME[1]} 0">
<freejoint name="cup"/>
<inertial pos="0 0 {CUP_HEIGHT / 2}" mass="{CUP_EMPTY_KG}" diaginertia="1e-4 1e-4 1e-4"/>
<geom name="cup" type="cylinder" pos="0 0 {CUP_HEIGHT / 2}" size="{CUP_RADIUS} {CUP_HEIGHT / 2}"
 {obj} friction="1.0 0.01 0.001" rgba="0.75 0.16 0.16 1"/>
</body>
<body name="wrist_target" mocap="true" pos="0 0 0.3"/>
<body name="wrist" pos="0 0 0.3">
<freejoint name="wrist"/>
<inertial pos="0 0 0" mass="0.2" diaginertia="2e-4 2e-4 2e-4"/>
{hand_bodies(hand)}
</body>
</worldbody>
<equality>
<weld name="arm" body1="wrist_target" body2="wrist" solref="0.02 1"/>
</equality>
<actuator>
{hand_actuators(hand)}
</actuator>
</mujoco>"""


_MODEL_XML: str | None = None


def build_model() -> mujoco.MjModel:
    """A fresh compiled model of the task (the XML is generated once per process)."""
    global _MODEL_XML
    if _MODEL_XML is None:
        _MODEL_XML = task_xml()
    return mujoco.MjModel.from_xml_string(_MODEL_XML)


def _pose(pos: np.ndarray, mat: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = np.asarray(mat).reshape(3, 3)
    t[:3, 3] = pos
    return t


class TaskSim:
    """One MuJoCo world of the task: reset to a layout, command, step, read its state."""

    def __init__(self) -> None:
        self.model = build_model()
        self.data = mujoco.MjData(self.model)
        m = self.model
        name = mujoco.mj_name2id
        self._wrist = name(m, mujoco.mjtObj.mjOBJ_BODY, "wrist")
        self._cup = name(m, mujoco.mjtObj.mjOBJ_BODY, "cup")
        self._mocap = m.body_mocapid[name(m, mujoco.mjtObj.mjOBJ_BODY, "wrist_target")]
        self._qadr = np.array([m.jnt_qposadr[name(m, mujoco.mjtObj.mjOBJ_JOINT, j)]
                               for j in JOINT_NAMES])  # fmt: skip
        self._act = np.array([name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, j) for j in JOINT_NAMES])
        self.pad_geoms = np.array([name(m, mujoco.mjtObj.mjOBJ_GEOM, pad_geom_name(f))
                                   for f in FINGERS])  # fmt: skip
        self.cup_geom = name(m, mujoco.mjtObj.mjOBJ_GEOM, "cup")
        self.table_geom = name(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
        self.hand_geoms = np.flatnonzero(np.isin(m.geom_bodyid, np.flatnonzero(self._in_hand())))
        self.layout = Layout(CUP_HOME.copy(), BOWL_AT.copy(), False)
        self.time = 0.0

    def _in_hand(self) -> np.ndarray:
        """Bodies of the hand (the wrist and everything under it)."""
        inside = np.zeros(self.model.nbody, bool)
        for b in range(self.model.nbody):
            p = b
            while p > 0 and p != self._wrist:
                p = self.model.body_parentid[p]
            inside[b] = p == self._wrist
        return inside

    def reset(self, layout: Layout, wrist: np.ndarray, joints: np.ndarray) -> None:
        """Start a rollout: the cup (with its contents' mass) at its place, the hand at rest."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.layout = layout
        kg = layout.cup_kg
        m.body_mass[self._cup] = kg
        # a solid cylinder's inertia; the water is modelled as frozen to the cup
        ixx = kg * (3 * CUP_RADIUS**2 + CUP_HEIGHT**2) / 12.0
        m.body_inertia[self._cup] = [ixx, ixx, kg * CUP_RADIUS**2 / 2.0]
        mujoco.mj_setConst(m, d)  # before the state is set: it works from qpos0
        cup_q = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "cup")]
        d.qpos[cup_q : cup_q + 7] = [*layout.cup_xy, 0.0, 1.0, 0.0, 0.0, 0.0]
        wq = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "wrist")]
        d.qpos[wq : wq + 3] = wrist[:3, 3]
        d.qpos[wq + 3 : wq + 7] = _wxyz(wrist[:3, :3])
        d.qpos[self._qadr] = joints
        self._set_command(wrist, joints)
        mujoco.mj_forward(m, d)
        self.time = 0.0

    def _set_command(self, wrist: np.ndarray, joints: np.ndarray) -> None:
        self.data.mocap_pos[self._mocap] = wrist[:3, 3]
        self.data.mocap_quat[self._mocap] = _wxyz(wrist[:3, :3])
        lo, hi = self.model.actuator_ctrlrange[self._act].T
        self.data.ctrl[self._act] = np.clip(joints, lo, hi)

    def step(self, wrist: np.ndarray, joints: np.ndarray) -> None:
        """Command a wrist pose and 22 joint targets and simulate one control period."""
        self._set_command(wrist, joints)
        mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS)
        self.time += 1.0 / CONTROL_HZ

    def wrist_pose(self) -> np.ndarray:
        """The measured wrist pose (4x4, world)."""
        return _pose(self.data.xpos[self._wrist], self.data.xmat[self._wrist])

    def joints(self) -> np.ndarray:
        """The measured 22 hand joints (rad), reference order."""
        return self.data.qpos[self._qadr].copy()

    def cup_pose(self) -> np.ndarray:
        """The cup's pose (base centre, z along its axis; 4x4, world)."""
        return _pose(self.data.xpos[self._cup], self.data.xmat[self._cup])

    def cup_contacts(self) -> tuple[set[int], bool]:
        """(Hand geoms touching the cup, whether the cup touches the table)."""
        g = self.data.contact.geom
        on_cup = g[(g == self.cup_geom).any(axis=1)]
        others = on_cup[on_cup != self.cup_geom]
        hand = others[np.isin(others, self.hand_geoms)]
        return set(hand.tolist()), bool((others == self.table_geom).any())


def _wxyz(r: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(r, dtype=np.float64).reshape(9))
    return q


__all__ = [
    "BOWL_HEIGHT",
    "BOWL_RADIUS",
    "CONTROL_HZ",
    "CUP_EMPTY_KG",
    "CUP_HOME",
    "SUBSTEPS",
    "TIMESTEP",
    "WATER_KG",
    "Layout",
    "TaskSim",
    "build_model",
    "task_xml",
]  # fmt: skip
