"""The Sharpa Wave hand as MuJoCo bodies, generated from the project's hand model.

The kinematics come from `uvta.ik.hand.load_hand` (the URDF the IK uses), so the joint order,
axes, origins and limits cannot drift from the rest of the project. Dynamics are the
vendor's published numbers (link masses, joint armature, friction loss and damping,
position-actuator gains); collision shapes are simple capsules along each phalanx, a box
for the palm and one capsule pad per fingertip (the elastomer over the distal phalanx, the
only geom whose contacts the tactile sensor feels).

Body frames: `wrist` is the project's wrist frame (x along the fingers, z out of the palm,
docs/conventions.md); `palm` is the URDF's palm frame `hand_C_MC` under it.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from uvta.hand import FINGERS, JOINT_NAMES
from uvta.ik.hand import HandModel, load_hand

#: The palm frame in the wrist frame: palm x (palmar) is wrist z, palm y (towards the
#: thumb) is wrist -y, palm z (along the fingers) is wrist x; the origins coincide, which
#: puts the knuckles ~0.1 m along wrist x, where the camera's drawing model has them.
WRIST_T_PALM = np.eye(4)
WRIST_T_PALM[:3, :3] = [[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]]

# Vendor link masses (kg), root to tip, per finger (thumb and little have five links).
_THUMB_MASS = (0.0025, 0.13587, 0.0025, 0.03078, 0.007981)
_FINGER_MASS = (0.00221, 0.04741, 0.01824, 0.004651)
_LITTLE_MASS = (0.12541, *_FINGER_MASS)
PALM_MASS = 0.6506
# Vendor joint dynamics by joint kind: armature, friction loss, damping.
_JOINT_CLASS = {
    "CMC": (0.0032, 0.132, 4.2e-5),
    "PCMC": (0.00012, 0.012, 4.2e-5),
    "MCP": (0.00265, 0.07456, 2.38e-5),
    "PIP": (0.0006, 0.01276, 4.06e-6),
    "DIP": (0.00042, 0.00378738, 1.21e-6),
}
# Vendor position-actuator stiffness (N m / rad) by joint-name suffix; damping ratio 0.9.
_KP = {"thumb_CMC_FE": 6.95, "thumb_CMC_AA": 13.2, "little_CMC": 1.38, "MCP_FE": 4.76,
       "MCP_AA": 6.62, "IP": 0.9, "PIP": 0.9, "DIP": 0.9}  # fmt: skip
_DAMP_RATIO = 0.9
PHALANX_RADIUS = 0.0085  # the Wave's fingers are about 17 mm wide
PAD_RADIUS = 0.0095
PALM_HALF = (0.012, 0.040, 0.048)  # palm box half sizes (m) along palm x, y, z
PALM_CENTRE = (-0.008, 0.0, 0.048)
# Collision groups: the hand collides with objects, never with itself.
HAND_CONTYPE, HAND_CONAFFINITY = 2, 1


def joint_class(name: str) -> str:
    """The vendor's dynamics class of a reference joint name."""
    if name == "little_CMC":
        return "PCMC"
    if name.startswith("thumb_CMC"):
        return "CMC"
    if "_MCP_" in name:
        return "MCP"
    return "DIP" if name.endswith("DIP") else "PIP"  # PIP and the thumb's IP


def joint_kp(name: str) -> float:
    """The vendor's position gain for a reference joint."""
    for key in (name, name.split("_", 1)[1]):
        if key in _KP:
            return _KP[key]
    raise KeyError(name)


def _masses(finger: str) -> tuple[float, ...]:
    return {"thumb": _THUMB_MASS, "little": _LITTLE_MASS}.get(finger, _FINGER_MASS)


def _vec(v: np.ndarray) -> str:
    return " ".join(f"{x:.10g}" for x in v)


def _quat_wxyz(r: np.ndarray) -> str:
    x, y, z, w = Rotation.from_matrix(r).as_quat()
    return _vec(np.array([w, x, y, z]))


def _inertial(mass: float, length: float) -> str:
    """A rod's inertia about its centre, floored for MuJoCo's tiny links."""
    i = max(mass * (length**2 + 3 * PHALANX_RADIUS**2) / 12.0, 1e-8)
    return f'<inertial pos="0 0 0" mass="{mass:.6g}" diaginertia="{i:.3g} {i:.3g} {i:.3g}"/>'


def pad_geom_name(finger: str) -> str:
    """Name of a fingertip's tactile pad geom."""
    return f"{finger}_pad"


def tip_site_name(finger: str) -> str:
    """Name of the site at a fingertip's URDF fingertip frame (x palmar, z distal)."""
    return f"{finger}_tip"


def hand_bodies(hand: HandModel) -> str:
    """MJCF of the palm body and its five finger chains (to be placed in the wrist body)."""
    geom = f'contype="{HAND_CONTYPE}" conaffinity="{HAND_CONAFFINITY}" rgba="0.6 0.58 0.56 1"'
    parts = [
        f'<body name="palm" pos="{_vec(WRIST_T_PALM[:3, 3])}" '
        f'quat="{_quat_wxyz(WRIST_T_PALM[:3, :3])}" gravcomp="1">',
        f'<inertial pos="{_vec(np.array(PALM_CENTRE))}" mass="{PALM_MASS}" '
        'diaginertia="8.1e-4 6.7e-4 2.7e-4"/>',
        f'<geom name="palm" type="box" pos="{_vec(np.array(PALM_CENTRE))}" '
        f'size="{_vec(np.array(PALM_HALF))}" {geom}/>',
    ]
    for f, chain in zip(FINGERS, hand.chains, strict=True):
        masses = _masses(f)
        joint_steps = [s for s in chain if s.joint >= 0]
        tail = chain[-1]
        closes = 0
        for k, step in enumerate(joint_steps):
            name = JOINT_NAMES[step.joint]
            nxt = joint_steps[k + 1].origin if k + 1 < len(joint_steps) else tail.origin
            end = nxt[:3, 3]
            length = float(np.linalg.norm(end))
            arm, loss, damp = _JOINT_CLASS[joint_class(name)]
            lo, hi = hand.lower[step.joint], hand.upper[step.joint]
            parts += [
                f'<body name="{name}_link" pos="{_vec(step.origin[:3, 3])}" '
                f'quat="{_quat_wxyz(step.origin[:3, :3])}" gravcomp="1">',
                _inertial(masses[k], length),
                f'<joint name="{name}" type="hinge" axis="{_vec(step.axis)}" '
                f'range="{lo:.10g} {hi:.10g}" armature="{arm}" frictionloss="{loss}" '
                f'damping="{damp}" limited="true"/>',
            ]
            closes += 1
            if k + 1 < len(joint_steps) and length > 1e-4:
                parts.append(f'<geom name="{name}" type="capsule" fromto="0 0 0 {_vec(end)}" '
                             f'size="{PHALANX_RADIUS}" {geom}/>')  # fmt: skip
        # The distal link carries the pad, from near its joint to just short of the tip, and
        # the fingertip frame as a site.
        tip = tail.origin
        along = tip[:3, 3] / max(np.linalg.norm(tip[:3, 3]), 1e-9)
        palmar = tip[:3, 0]
        a = 0.25 * tip[:3, 3] + 0.002 * palmar
        b = tip[:3, 3] - (PAD_RADIUS - 0.002) * along + 0.002 * palmar
        parts += [
            f'<geom name="{pad_geom_name(f)}" type="capsule" fromto="{_vec(a)} {_vec(b)}" '
            f'size="{PAD_RADIUS}" friction="1.2 0.01 0.001" solref="0.01 1" '
            f"{geom.replace('0.6 0.58 0.56 1', '0.25 0.7 0.3 1')}/>",
            f'<site name="{tip_site_name(f)}" pos="{_vec(tip[:3, 3])}" '
            f'quat="{_quat_wxyz(tip[:3, :3])}" size="0.002"/>',
        ]
        parts += ["</body>"] * closes
    parts.append("</body>")
    return "\n".join(parts)


def hand_actuators(hand: HandModel) -> str:
    """One position actuator per joint, in the reference order, over the joint's range."""
    rows = []
    for i, name in enumerate(hand.joint_names):
        lo, hi = hand.lower[i], hand.upper[i]
        rows.append(f'<position name="{name}" joint="{name}" kp="{joint_kp(name)}" '
                    f'dampratio="{_DAMP_RATIO}" ctrlrange="{lo:.10g} {hi:.10g}"/>')  # fmt: skip
    return "\n".join(rows)


def default_hand() -> HandModel:
    """The project's Sharpa Wave hand model (ik/sharpa_wave.urdf)."""
    return load_hand()


__all__ = ["HAND_CONAFFINITY", "HAND_CONTYPE", "PALM_MASS", "WRIST_T_PALM", "default_hand",
           "hand_actuators", "hand_bodies", "joint_class", "joint_kp", "pad_geom_name",
           "tip_site_name"]  # fmt: skip
