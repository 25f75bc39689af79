"""The scripted demonstration every emulator reads, so that all simulated streams agree.

One `Scene` is a deterministic function of (seed, time): a right hand reaches for a cup on
the table, closes on it, lifts it and feels its weight; a full cup is poured into a second
container and put back, an empty one is set down again; then the hand lets go, once per
cycle. It gives the wrist pose (trackers), the 22 Sharpa joints (encoders), the
fingertip contact forces and ADC counts (FSR) and fingertip points plus object geometry (the
camera renderer). Plausible, smooth and repeatable; not a physics engine.

Frames (docs/conventions.md): `world` is the reference tracker on the table (z up, table at
z = 0); `wrist` has x along the fingers, z out of the palm; trackers report poses in the
tracking system's own frame `lighthouse`.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from uvta.drivers.fsr_codec import ADC_MAX
from uvta.hand import FINGER_JOINTS, JOINT_LOWER, JOINT_UPPER

CUP_RADIUS = 0.04
CUP_HEIGHT = 0.12

# Hand open and fully closed (fist) postures; a finger stops where it meets the cup.
_Q_OPEN = np.concatenate(
    [
        [0.35, 0.10, 0.10, 0.00, 0.10],
        [0.10, 0.05, 0.10, 0.05],
        [0.10, 0.00, 0.10, 0.05],
        [0.10, -0.05, 0.10, 0.05],
        [0.05, 0.10, -0.10, 0.10, 0.05],
    ]
)
_Q_FIST = np.concatenate(
    [
        [1.60, 0.25, 1.20, 0.10, 1.50],
        [1.50, -0.05, 1.65, 1.30],
        [1.50, 0.00, 1.65, 1.30],
        [1.50, 0.05, 1.65, 1.30],
        [0.25, 1.50, 0.10, 1.65, 1.30],
    ]
)
# Closure at which each finger touches the cup (little finger barely reaches it).
_CONTACT_AT = np.array([0.42, 0.38, 0.36, 0.40, 0.55])
_FULL_GRIP_N = np.array([7.0, 5.0, 5.5, 4.0, 2.0])  # contact force at full closure, N
# FSR region centres on the fingertip pad (u across, v along), in region units:
# 0 distal-radial, 1 distal-ulnar, 2 proximal-radial, 3 proximal-ulnar.
_REGION_GRID = np.array([[-0.5, 0.5], [0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])

# Wrist orientation for a side grasp: fingers along world +x, palm facing world +y, so the
# thumb is on top. Columns are the wrist axes in world.
_R_GRASP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
# Palm centre relative to the wrist origin, and the wrist offset that puts the palm on the
# cup's side wall.
_GRASP_OFFSET = np.array([-0.075, -(CUP_RADIUS + 0.035), 0.06])

#: Where the trackers sit: the reference tracker in the lighthouse frame, the wrist tracker in
#: the wrist frame (on the back of the wrist adapter). Both fixed by the rig's mechanics.
LIGHTHOUSE_T_REFERENCE = np.array(
    [[0.0, -1.0, 0.0, 1.20], [1.0, 0.0, 0.0, -0.40], [0.0, 0.0, 1.0, 0.85], [0.0, 0.0, 0.0, 1.0]]
)
WRIST_T_TRACKER = np.array(
    [[1.0, 0.0, 0.0, -0.02], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, -0.045], [0.0, 0.0, 0.0, 1.0]]
)
#: The wrist camera in the wrist frame: behind the knuckles on the back of the hand, looking
#: along the fingers and tilted 35 degrees towards the palm side (optical z forward, y down
#: along wrist +y, so that in the side grasp the table is at the bottom of the image).
_CAM_TILT = np.deg2rad(35.0)
WRIST_T_CAMERA = np.eye(4)
WRIST_T_CAMERA[:3, :3] = np.array(  # columns: optical x, y (down), z (forward) in wrist axes
    [
        [np.sin(_CAM_TILT), 0.0, np.cos(_CAM_TILT)],
        [0.0, 1.0, 0.0],
        [-np.cos(_CAM_TILT), 0.0, np.sin(_CAM_TILT)],
    ]
)
WRIST_T_CAMERA[:3, 3] = [0.02, 0.0, -0.04]


def _smoothstep(s: float) -> float:
    s = 0.0 if s < 0.0 else 1.0 if s > 1.0 else s
    return s * s * (3.0 - 2.0 * s)


def _keyframes(p: float, times: list[float], values: Any) -> Any:
    """Value at phase `p`, blending keyframe values with a smoothstep between neighbours.

    Scalar Python arithmetic on purpose: the emulators call this thousands of times a
    second, and numpy's per-call overhead on scalars costs more than the work.
    """
    i = min(max(bisect.bisect_right(times, p) - 1, 0), len(times) - 2)
    s = _smoothstep((p - times[i]) / (times[i + 1] - times[i]))
    return values[i] + (values[i + 1] - values[i]) * s


def pose_matrix(position: np.ndarray, quaternion_xyzw: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a position and an x, y, z, w quaternion."""
    t = np.eye(4)
    t[:3, :3] = Rotation.from_quat(quaternion_xyzw).as_matrix()
    t[:3, 3] = position
    return t


def matrix_pose(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, quaternion x, y, z, w) of a 4x4 transform."""
    return t[:3, 3].copy(), Rotation.from_matrix(t[:3, :3]).as_quat()


@dataclass(frozen=True)
class SceneConfig:
    """What varies between simulated demonstrations."""

    seed: int = 0
    cycle_s: float = 8.0  # one reach-grasp-(pour)-place-release cycle
    # Robot demonstrations: the scene layout, objects and start pose are the same every time
    # (only whether the cup is full varies); human ones vary them from cycle to cycle.
    fixed_layout: bool = False
    glove: str | None = None  # "green", "black", "white", "robot"; None: chosen by the seed
    full: bool | None = None  # force every cup full (True) or empty (False); None: per cycle


GLOVES = ("green", "black", "white")
#: Object and background colours (BGR) a human demonstration's cycle draws from.
CUP_COLOURS = ((40, 40, 190), (170, 60, 60), (60, 150, 200), (120, 60, 140))
TABLE_COLOURS = ((160, 190, 215), (150, 160, 150), (200, 200, 200), (110, 140, 170))
FULL_LOAD_N = 2.5  # extra grip needed to hold a full cup (its water); the task's hidden fact
EMPTY_LOAD_N = 0.3  # the empty cup's own weight


@dataclass(frozen=True)
class Cycle:
    """One demonstration cycle: where the objects are, what they look like, whether the cup
    holds water. Whether it is full is only felt (grip load), never seen: the cup is opaque."""

    index: int
    cup_home: np.ndarray
    target: np.ndarray
    pour_angle: float
    full: bool
    cup_bgr: tuple[int, int, int]
    table_bgr: tuple[int, int, int]
    p_times: list[float]
    p_values: np.ndarray
    c_times: list[float]
    c_values: list[float]
    a_times: list[float]
    a_values: list[float]
    release_at: float  # phase at which the hand starts opening
    wrist_t_cup: np.ndarray


class Scene:
    """Deterministic demonstration: every query is a pure function of (seed, t seconds).

    The task is a liquid transfer in which touch carries what vision lacks: each cycle the
    hand grasps an opaque cup, lifts it and holds it still for a moment; a full cup (felt as
    the extra grip its weight needs) is carried to the container and poured, an empty one is
    put back and let go. From the wrist camera the two look the same until the hand moves.
    """

    def __init__(self, config: SceneConfig | None = None) -> None:
        self.config = config or SceneConfig()
        seed = self.config.seed
        rng = np.random.default_rng(seed)
        self._cup0 = np.array([0.35, 0.0, 0.0]) + np.r_[rng.uniform(-0.03, 0.03, 2), 0.0]
        self._target0 = np.array([0.35, 0.25, 0.0]) + np.r_[rng.uniform(-0.03, 0.03, 2), 0.0]
        self._pour0 = rng.uniform(1.5, 1.9)  # rad about the forearm axis
        self._contact_at = _CONTACT_AT + rng.uniform(-0.03, 0.03, 5)
        self._grip = _FULL_GRIP_N * rng.uniform(0.8, 1.2, 5)
        # Physiological tremor: a few slow sines per axis with seeded phases.
        self._tremor_f = rng.uniform(0.3, 1.7, (3, 3))
        self._tremor_ph = rng.uniform(0, 2 * np.pi, (3, 3))
        self._finger_ph = rng.uniform(0, 2 * np.pi, 22)
        # Contact centroid on each fingertip pad (u across, v along), in region units.
        self._centroid = rng.uniform(-0.15, 0.15, (5, 2))
        self._rest = rng.integers(40, 120, 20)
        if self.config.fixed_layout:
            self._cup0, self._target0 = np.array([0.35, 0.0, 0.0]), np.array([0.35, 0.25, 0.0])
            self._pour0 = 1.7
        self.glove = self.config.glove or ("robot" if self.config.fixed_layout
                                           else GLOVES[seed % len(GLOVES)])  # fmt: skip
        self._cycles: dict[int, Cycle] = {}

    # -- cycles ------------------------------------------------------------------------------
    def cycle(self, t: float) -> Cycle:
        """The demonstration cycle that time `t` falls in (cached; built on first use)."""
        k = int(t // self.config.cycle_s)
        c = self._cycles.get(k)
        if c is None:
            c = self._cycles[k] = self._build_cycle(k)
        return c

    def _build_cycle(self, k: int) -> Cycle:
        # Per-cycle draws come from their own stream so that every process (each emulator
        # builds its own Scene) agrees on cycle k without replaying cycles 0..k-1.
        rng = np.random.default_rng([self.config.seed, k % (1 << 32), 7])  # k < 0 before t0
        full = bool(rng.random() < 0.5) if self.config.full is None else self.config.full
        if k == 0 and self.config.full is None and not self.config.fixed_layout:
            full = True  # the first cycle of every run pours: a recognisable demonstration
        if self.config.fixed_layout:
            cup, target, pour = self._cup0, self._target0, self._pour0
            cup_bgr, table_bgr = CUP_COLOURS[0], TABLE_COLOURS[0]
        else:
            cup = self._cup0 + np.r_[rng.uniform(-0.03, 0.03, 2), 0.0] * (k > 0)
            target = self._target0 + np.r_[rng.uniform(-0.03, 0.03, 2), 0.0] * (k > 0)
            pour = self._pour0 + rng.uniform(-0.15, 0.15) * (k > 0)
            cup_bgr = CUP_COLOURS[int(rng.integers(len(CUP_COLOURS))) if k else 0]
            table_bgr = TABLE_COLOURS[int(rng.integers(len(TABLE_COLOURS))) if k else 0]
        g = cup + _GRASP_OFFSET
        home = g + np.array([-0.15, -0.08, 0.10])
        pre = g + np.array([-0.04, -0.04, 0.02])
        lift = g + np.array([0.0, 0.0, 0.10])
        # Shared opening: reach, pre-grasp, grasp, close, lift, hold still (the weighing).
        p_times = [0.0, 0.10, 0.16, 0.26, 0.34, 0.42]
        p_values = [home, pre, g, g, lift, lift]
        if full:  # carry, pour, back, place, open, home
            tp = target + _GRASP_OFFSET + np.array([0.0, -0.02, 0.12])
            p_times += [0.52, 0.68, 0.76, 0.84, 0.90, 1.0]
            p_values += [tp, tp, lift, g, g, home]
            c_times, c_values = [0.0, 0.17, 0.25, 0.84, 0.90, 1.0], [0.0, 0.0, 1.0, 1.0, 0.0, 0.0]
            a_times, a_values = [0.0, 0.52, 0.60, 0.68, 1.0], [0.0, 0.0, 1.0, 0.0, 0.0]
            release = 0.84
        else:  # put it back down, open, withdraw
            p_times += [0.52, 0.58, 0.66, 1.0]
            p_values += [g, g, pre, home]
            c_times, c_values = [0.0, 0.17, 0.25, 0.52, 0.58, 1.0], [0.0, 0.0, 1.0, 1.0, 0.0, 0.0]
            a_times, a_values = [0.0, 1.0], [0.0, 0.0]
            release = 0.52
        grasp = np.eye(4)
        grasp[:3, :3] = _R_GRASP
        grasp[:3, 3] = g
        cup_t = np.eye(4)
        cup_t[:3, 3] = cup
        return Cycle(k, cup, target, float(pour), full, cup_bgr, table_bgr, p_times,
                     np.array(p_values), c_times, c_values, a_times, a_values, release,
                     np.linalg.inv(grasp) @ cup_t)  # fmt: skip

    @property
    def cup_home(self) -> np.ndarray:
        """Where the first cycle's cup stands (world)."""
        return self.cycle(0.0).cup_home

    @property
    def target(self) -> np.ndarray:
        """Where the first cycle's container stands (world)."""
        return self.cycle(0.0).target

    def full(self, t: float) -> bool:
        """Whether the cup of the cycle at time t holds water (felt, not seen)."""
        return self.cycle(t).full

    def phase(self, t: float) -> float:
        """Where in the cycle time `t` falls, in [0, 1)."""
        return (t / self.config.cycle_s) % 1.0

    def closure(self, t: float) -> float:
        """How far the hand is commanded to close: 0 open, 1 fully gripping."""
        c = self.cycle(t)
        return float(_keyframes(self.phase(t), c.c_times, c.c_values))

    def carrying(self, t: float) -> bool:
        """Whether the cup is held after the grasp closed (lifted, carried or set down)."""
        return self._carrying(self.cycle(t), self.phase(t))

    @staticmethod
    def _carrying(c: Cycle, p: float) -> bool:
        return 0.26 < p < c.release_at and _keyframes(p, c.c_times, c.c_values) > 0.9

    def cup_pose(self, t: float) -> np.ndarray:
        """4x4 pose of the cup (base centre, z along its axis) in world.

        On the table it stands at its home; while carried it moves rigidly with the wrist.
        """
        c = self.cycle(t)
        if not self._carrying(c, self.phase(t)):
            out = np.eye(4)
            out[:3, 3] = c.cup_home
            return out
        return self.wrist_pose(t) @ c.wrist_t_cup

    def wrist_pose(self, t: float) -> np.ndarray:
        """4x4 pose of the wrist in world (the reference tracker frame)."""
        c, p = self.cycle(t), self.phase(t)
        pos = _keyframes(p, c.p_times, c.p_values)
        pour = _keyframes(p, c.a_times, c.a_values) * c.pour_angle
        tw = 2 * np.pi * self._tremor_f * t + self._tremor_ph
        pos = pos + 0.0015 * np.sin(tw[0]).sum() / 3 * np.array([1.0, 0.6, 0.4])
        tilt = 0.01 * np.sin(tw[1])
        rot = _R_GRASP @ Rotation.from_rotvec([-pour + tilt[0], tilt[1], tilt[2]]).as_matrix()
        out = np.eye(4)
        out[:3, :3] = rot
        out[:3, 3] = pos
        return out

    def joints(self, t: float) -> np.ndarray:
        """The 22 hand joint angles (rad) in Sharpa reference order, within the limits."""
        c = self.closure(t)
        reach = np.empty(22)
        for f, idx in enumerate(FINGER_JOINTS):
            reach[list(idx)] = min(c, self._contact_at[f])
        reach = reach / max(self._contact_at.max(), 1e-9)
        q = _Q_OPEN + (_Q_FIST - _Q_OPEN) * reach * 0.9
        q = q + 0.01 * np.sin(2 * np.pi * 0.7 * t + self._finger_ph)
        return np.clip(q, JOINT_LOWER, JOINT_UPPER)

    def contact_force(self, t: float) -> np.ndarray:
        """Normal force (N) on each of the 4 FSR regions of each fingertip, shape (5, 4)."""
        cyc, p = self.cycle(t), self.phase(t)
        c = _keyframes(p, cyc.c_times, cyc.c_values)
        squeeze = np.maximum(c - self._contact_at, 0.0) / (1.0 - self._contact_at)
        total = self._grip * squeeze**1.5
        if self._carrying(cyc, p) and p > 0.27:  # off the table: the cup's weight is held
            load = FULL_LOAD_N if cyc.full else EMPTY_LOAD_N
            total = total + load * _smoothstep((p - 0.27) / 0.05) * (squeeze > 0)
        pour = _keyframes(p, cyc.a_times, cyc.a_values)
        centroid = self._centroid + np.array([0.0, 0.25 * pour])  # the cup's weight rolls it
        d2 = ((_REGION_GRID[None, :, :] - centroid[:, None, :]) ** 2).sum(-1)
        w = np.exp(-d2 / 0.5)
        w = w / w.sum(1, keepdims=True)
        return total[:, None] * w

    def fsr_counts(self, t: float) -> np.ndarray:
        """Noise-free ADC counts of the 20 taxels (finger-major), as the board reads them.

        An FSR in a voltage divider: conductance grows about linearly with force, so the
        counts saturate as F / (F + F_half).
        """
        f = self.contact_force(t).reshape(20)
        span = ADC_MAX - self._rest
        return (self._rest + span * f / (f + 6.0)).astype(np.uint16)

    def fingertips(self, t: float) -> np.ndarray:
        """Approximate fingertip positions (5, 3) in the wrist frame, for drawing the hand."""
        return finger_points(self.joints(t))[:, -1, :]

    def tracker_pose(self, role: str, t: float) -> np.ndarray:
        """4x4 pose of tracker `role` ("reference" or "wrist") in the lighthouse frame."""
        if role == "reference":
            return LIGHTHOUSE_T_REFERENCE.copy()
        if role == "wrist":
            return LIGHTHOUSE_T_REFERENCE @ self.wrist_pose(t) @ WRIST_T_TRACKER
        raise ValueError(f"unknown tracker role {role!r}; expected 'reference' or 'wrist'")


# Finger chains for drawing: MCP base in the wrist frame, finger direction in the palm plane,
# phalanx lengths (m). Flexion curls towards +z (the palm side).
_FINGER_BASE = np.array(
    [[0.035, -0.030, 0.010], [0.095, -0.028, 0.0], [0.098, -0.005, 0.0],
     [0.094, 0.016, 0.0], [0.086, 0.035, 0.0]]
)  # fmt: skip
_FINGER_DIR = np.deg2rad([-40.0, -4.0, 0.0, 4.0, 9.0])
_PHALANX = np.array(
    [[0.045, 0.035, 0.030], [0.045, 0.026, 0.022], [0.050, 0.030, 0.023],
     [0.047, 0.028, 0.022], [0.038, 0.022, 0.020]]
)  # fmt: skip


def finger_points(q: np.ndarray) -> np.ndarray:
    """Joint and tip points of each finger (5, 4, 3) in the wrist frame for joint vector q.

    A drawing model only (planar chains with abduction), not the Sharpa kinematics.
    """
    pts = np.zeros((5, 4, 3))
    for f, idx in enumerate(FINGER_JOINTS):
        if f == 0:
            flex = [q[0] * 0.5 + q[2] * 0.5, q[2], q[4]]
            abd = q[1] + q[3]
        elif f == 4:
            flex = [q[18], q[20], q[21]]
            abd = q[19]
        else:
            flex = [q[idx[0]], q[idx[2]], q[idx[3]]]
            abd = q[idx[1]]
        yaw = _FINGER_DIR[f] + abd
        along = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        p = _FINGER_BASE[f].copy()
        pts[f, 0] = p
        phi = 0.0
        for k in range(3):
            phi += flex[k]
            p = p + _PHALANX[f, k] * (np.cos(phi) * along + np.array([0.0, 0.0, np.sin(phi)]))
            pts[f, k + 1] = p
    return pts
