"""The Sharpa Wave hand model: a kinematic URDF parsed into five fingertip chains.

The project's own description is `sharpa_wave.urdf` beside this file; any URDF with the same
joint and fingertip names (the vendor's full description, for one) loads the same way. The
parsed chains are the single source of the kinematics: the NumPy FK here, the CasADi FK in
`uvta.ik.symbolic` and the pytorch-kinematics chain all come from the same file.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uvta.hand import FINGERS, JOINT_NAMES, VENDOR_FINGER_WORDS

DEFAULT_URDF = Path(__file__).with_name("sharpa_wave.urdf")
#: Prefix of the right hand's joint and link names in the Sharpa descriptions.
PREFIX = "right_"
#: Fingertip frame of each finger (uvta.hand.FINGERS order), without the prefix.
TIP_LINKS = tuple(f"{f}_fingertip" for f in FINGERS)
ROOT_LINK = "hand_C_MC"  # the palm frame


class HandModelError(ValueError):
    """A hand description that cannot be used: which file, what is wrong, what to do."""


@dataclass(frozen=True)
class Step:
    """One link of a fingertip chain: a fixed transform, then a rotation about `axis`.

    `joint` is the index in the reference joint order, or -1 for the fixed tail that ends at
    the fingertip frame.
    """

    origin: np.ndarray  # (4, 4) parent joint frame -> this joint's frame at zero angle
    joint: int
    axis: np.ndarray  # (3,) unit axis in this joint's frame


@dataclass(frozen=True)
class HandModel:
    """Five fingertip chains of a hand with 22 revolute joints in the reference order."""

    path: Path
    joint_names: tuple[str, ...]
    lower: np.ndarray  # (22,) rad
    upper: np.ndarray  # (22,) rad
    chains: tuple[tuple[Step, ...], ...]  # per finger, root to fingertip
    #: Joint and fingertip link names as the file spells them (the vendor's say "pinky").
    file_joint_names: tuple[str, ...] = ()
    file_tip_links: tuple[str, ...] = ()
    #: (22,) rad/s, each joint's <limit velocity>; inf where the file gives none.
    velocity: np.ndarray = field(default_factory=lambda: np.full(len(JOINT_NAMES), np.inf))

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Fingertip poses (..., 5, 4, 4) in the palm frame for joint vectors q (..., 22)."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape[-1] != len(self.joint_names):
            raise ValueError(f"q must end in {len(self.joint_names)} joints, got {q.shape}")
        out = np.empty((*q.shape[:-1], len(self.chains), 4, 4))
        for f, chain in enumerate(self.chains):
            t = np.broadcast_to(np.eye(4), (*q.shape[:-1], 4, 4))
            for step in chain:
                t = t @ step.origin
                if step.joint >= 0:
                    t = t @ rotation4(step.axis, q[..., step.joint])
            out[..., f, :, :] = t
        return out

    def chain_points(self, q: np.ndarray) -> list[np.ndarray]:
        """Per finger, the joint positions from the palm to the fingertip (k, 3), palm frame:
        the hand as a viewer draws it, for one joint vector (22,)."""
        q = np.asarray(q, dtype=np.float64).reshape(len(self.joint_names))
        out = []
        for chain in self.chains:
            t = np.eye(4)
            pts = [t[:3, 3].copy()]
            for step in chain:
                t = t @ step.origin
                if step.joint >= 0:
                    t = t @ rotation4(step.axis, q[step.joint])
                pts.append(t[:3, 3].copy())
            out.append(np.array(pts))
        return out

    def tips(self, q: np.ndarray) -> np.ndarray:
        """Fingertip positions (..., 5, 3) in the palm frame, metres."""
        return self.fk(q)[..., :3, 3]

    def torch_chain(self) -> Any:
        """The pytorch-kinematics chain of this URDF (float32, for batched FK on tensors)."""
        try:
            import pytorch_kinematics as pk
        except ImportError:
            raise HandModelError(
                f"hand model {self.path}: pytorch-kinematics is not installed; "
                "pip install pytorch-kinematics"
            ) from None
        # float32: casting a built chain to float64 fails in pytorch-kinematics 0.10.
        return pk.build_chain_from_urdf(self.path.read_bytes())

    def torch_joint_order(self) -> list[str]:
        """URDF joint names in the reference order, as the torch chain names them."""
        return list(self.file_joint_names)

    def torch_tip_frames(self) -> list[str]:
        """Fingertip link names, finger order thumb..little, as the torch chain names them."""
        return list(self.file_tip_links)


def _spelled(name: str, names_in_file: set[str]) -> str:
    """`name` with the hand's prefix as the file spells it: ours, or the vendor's finger word."""
    ours = PREFIX + name
    if ours not in names_in_file:
        for word, theirs in VENDOR_FINGER_WORDS.items():
            if PREFIX + name.replace(word, theirs) in names_in_file:
                return PREFIX + name.replace(word, theirs)
    return ours


def load_hand(urdf: str | Path | None = None) -> HandModel:
    """Parse a hand URDF (default: the project's Sharpa Wave model) into fingertip chains."""
    path = Path(urdf) if urdf is not None else DEFAULT_URDF
    try:
        root = ET.parse(path).getroot()
    except FileNotFoundError:
        raise HandModelError(f"hand model {path}: file not found; check the path") from None
    except (OSError, ET.ParseError) as e:
        raise HandModelError(f"hand model {path}: cannot read: {e}; give a URDF file") from None
    joints = {}
    by_child = {}
    for el in root.iter("joint"):
        j = _parse_joint(el, path)
        joints[j["name"]] = j
        by_child[j["child"]] = j
    index = {_spelled(n, set(joints)): i for i, n in enumerate(JOINT_NAMES)}
    missing = [n for n in index if n not in joints]
    if missing:
        raise HandModelError(
            f"hand model {path}: no joint {missing[0]} ({len(missing)} of 22 missing); "
            "a hand URDF needs the Sharpa reference joint names"
        )
    lower = np.array([joints[n]["lower"] for n in index])
    upper = np.array([joints[n]["upper"] for n in index])
    bad = [n for n, lo, hi in zip(index, lower, upper, strict=True) if not lo <= hi]
    if bad:  # NaN (no <limit>) fails the comparison too
        raise HandModelError(
            f"hand model {path}: joint {bad[0]} has no usable <limit lower upper>; "
            "the IK needs every joint's limits"
        )
    tips = tuple(_spelled(tip, set(by_child)) for tip in TIP_LINKS)
    chains = tuple(_chain(tip, by_child, index, path) for tip in tips)
    used = sorted(s.joint for c in chains for s in c if s.joint >= 0)
    if used != list(range(len(JOINT_NAMES))):
        raise HandModelError(
            f"hand model {path}: the fingertip chains do not use each of the 22 joints once; "
            "check the joints' parent and child links"
        )
    velocity = np.array([joints[n]["velocity"] for n in index])
    velocity[~(velocity > 0.0)] = np.inf  # absent, zero or NaN: no speed limit known
    return HandModel(path, JOINT_NAMES, lower, upper, chains, tuple(index), tips, velocity)


def _parse_joint(el: ET.Element, path: Path) -> dict[str, Any]:
    name = el.get("name", "?")
    kind = el.get("type", "")
    parent, child = el.find("parent"), el.find("child")
    if parent is None or child is None:
        raise HandModelError(f"hand model {path}: joint {name} lacks parent or child")
    origin = el.find("origin")
    xyz = _floats(origin.get("xyz", "0 0 0") if origin is not None else "0 0 0", name, path)
    rpy = _floats(origin.get("rpy", "0 0 0") if origin is not None else "0 0 0", name, path)
    axis_el = el.find("axis")
    axis = _floats(axis_el.get("xyz", "1 0 0") if axis_el is not None else "1 0 0", name, path)
    limit = el.find("limit")
    lower = float(limit.get("lower", "nan")) if limit is not None else math.nan
    upper = float(limit.get("upper", "nan")) if limit is not None else math.nan
    velocity = float(limit.get("velocity", "nan")) if limit is not None else math.nan
    if kind == "revolute" and np.linalg.norm(axis) < 1e-12:
        raise HandModelError(f"hand model {path}: joint {name} has a zero axis")
    return {
        "name": name,
        "type": kind,
        "parent": parent.get("link"),
        "child": child.get("link"),
        "origin": urdf_transform(xyz, rpy),
        "axis": axis / max(np.linalg.norm(axis), 1e-12),
        "lower": lower,
        "upper": upper,
        "velocity": velocity,
    }


def _chain(
    tip: str, by_child: dict[str, dict[str, Any]], index: dict[str, int], path: Path
) -> tuple[Step, ...]:
    """Root-to-tip steps, with consecutive fixed transforms folded into one."""
    joints = []
    link = tip
    while link != PREFIX + ROOT_LINK:
        if link not in by_child:
            raise HandModelError(
                f"hand model {path}: link {link} is not connected to {PREFIX + ROOT_LINK}; "
                "a hand URDF needs the Sharpa link names"
            )
        joints.append(by_child[link])
        link = by_child[link]["parent"]
    steps = []
    pending = np.eye(4)
    for j in reversed(joints):
        pending = pending @ j["origin"]
        if j["type"] == "fixed":
            continue
        if j["type"] != "revolute" or j["name"] not in index:
            raise HandModelError(
                f"hand model {path}: joint {j['name']} ({j['type']}) on the way to {tip} is "
                "not one of the 22 revolute reference joints"
            )
        steps.append(Step(pending, index[j["name"]], j["axis"]))
        pending = np.eye(4)
    steps.append(Step(pending, -1, np.zeros(3)))
    return tuple(steps)


def _floats(text: str, name: str, path: Path) -> np.ndarray:
    try:
        v = np.array([float(t) for t in text.split()])
    except ValueError:
        v = np.empty(0)
    if v.shape != (3,):
        raise HandModelError(f"hand model {path}: joint {name} has a bad vector {text!r}")
    return v


def urdf_transform(xyz: np.ndarray, rpy: np.ndarray) -> np.ndarray:
    """URDF origin: rotation Rz(yaw) Ry(pitch) Rx(roll), then the translation."""
    cr, sr = math.cos(rpy[0]), math.sin(rpy[0])
    cp, sp = math.cos(rpy[1]), math.sin(rpy[1])
    cy, sy = math.cos(rpy[2]), math.sin(rpy[2])
    t = np.eye(4)
    t[:3, :3] = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    t[:3, 3] = xyz
    return t


def rotation4(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Homogeneous rotations (..., 4, 4) about a fixed unit axis (Rodrigues)."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle)[..., None, None], np.sin(angle)[..., None, None]
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    r = np.eye(3) * c + s * k + (1.0 - c) * np.outer(axis, axis)
    out = np.zeros((*angle.shape, 4, 4))
    out[..., :3, :3] = r
    out[..., 3, 3] = 1.0
    return out
