"""Exoskeleton forward kinematics: 22 encoder angles -> five fingertip poses.

The description file (default `exo_hand.toml` beside this module) gives, per finger, the
first joint's place in the exoskeleton base frame (the dorsal plate), then for each joint
its encoder, axis, linkage gain, zero offset and the link to the next joint. A joint turns
the finger frame about its axis by gain * (encoder angle - zero), then the link moves along
the turned frame. The calibration `palm_T_exo` places the base frame in the Sharpa palm
frame. Fingertip frames follow the Sharpa convention: z along the distal phalanx, x palmar.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from uvta.hand import FINGERS, JOINT_NAMES
from uvta.ik.hand import rotation4, urdf_transform
from uvta.tomlsection import read_toml

DEFAULT_EXO = Path(__file__).with_name("exo_hand.toml")
N_ENCODERS = len(JOINT_NAMES)


class ExoModelError(ValueError):
    """An exoskeleton description problem: which file, what is wrong, what to do."""


@dataclass(frozen=True)
class ExoJoint:
    """One exoskeleton joint and the encoder that reads it."""

    name: str
    encoder: int  # index into the 22 encoder angles
    axis: np.ndarray  # (3,) unit, in the finger frame before this joint turns
    gain: float  # joint rad per encoder rad (linkage ratio and sign)
    zero: float  # encoder angle (rad) at the joint's zero
    link: np.ndarray  # (3,) m, to the next joint (or the tip), in the turned frame


@dataclass(frozen=True)
class ExoFinger:
    """A finger chain from its base pose in the exo frame to its fingertip."""

    name: str
    base: np.ndarray  # (4, 4) exo base frame -> finger frame at the first joint
    joints: tuple[ExoJoint, ...]
    tip: np.ndarray  # (3,) m, fingertip point beyond the last link


@dataclass(frozen=True)
class ExoModel:
    """The exoskeleton's kinematics and its mounting on the hand."""

    fingers: tuple[ExoFinger, ...]  # thumb..little
    palm_T_exo: np.ndarray  # (4, 4) exo base frame in the Sharpa palm frame
    path: Path | None = None

    def with_calibration(
        self, palm_T_exo: np.ndarray | None = None, zero: np.ndarray | None = None
    ) -> ExoModel:
        """A copy with a calibrated mounting and/or per-encoder zero offsets (22,) rad."""
        fingers = self.fingers
        if zero is not None:
            z = np.asarray(zero, dtype=np.float64)
            if z.shape != (N_ENCODERS,):
                raise ValueError(f"zero must hold {N_ENCODERS} encoder offsets, got {z.shape}")
            fingers = tuple(
                replace(f, joints=tuple(replace(j, zero=float(z[j.encoder])) for j in f.joints))
                for f in fingers
            )
        t = self.palm_T_exo if palm_T_exo is None else _rigid(palm_T_exo, "palm_T_exo")
        return ExoModel(fingers, t, self.path)

    def fingertip_poses(self, angles: np.ndarray, frame: str = "palm") -> np.ndarray:
        """Fingertip poses (..., 5, 4, 4) for encoder angles (..., 22), in "palm" or "exo"."""
        a = np.asarray(angles, dtype=np.float64)
        if a.shape[-1] != N_ENCODERS:
            raise ValueError(f"angles must end in {N_ENCODERS} encoders, got {a.shape}")
        if frame not in ("palm", "exo"):
            raise ValueError(f"frame must be 'palm' or 'exo', got {frame!r}")
        root = self.palm_T_exo if frame == "palm" else np.eye(4)
        out = np.empty((*a.shape[:-1], len(self.fingers), 4, 4))
        for f, finger in enumerate(self.fingers):
            t = np.broadcast_to(root @ finger.base, (*a.shape[:-1], 4, 4))
            for j in finger.joints:
                t = t @ rotation4(j.axis, j.gain * (a[..., j.encoder] - j.zero))
                t = t @ _translation(j.link)
            out[..., f, :, :] = t @ _translation(finger.tip)
        return out

    def fingertips(self, angles: np.ndarray, frame: str = "palm") -> np.ndarray:
        """Fingertip positions (..., 5, 3), metres, in "palm" or "exo"."""
        return self.fingertip_poses(angles, frame)[..., :3, 3]

    def chain_points(self, angles: np.ndarray) -> list[np.ndarray]:
        """Per finger, the joint positions from its base to the fingertip (k, 3), palm frame:
        the exoskeleton as a viewer draws it, for one angle vector (22,)."""
        a = np.asarray(angles, dtype=np.float64).reshape(N_ENCODERS)
        out = []
        for finger in self.fingers:
            t = self.palm_T_exo @ finger.base
            pts = [t[:3, 3]]
            for j in finger.joints:
                t = t @ rotation4(j.axis, j.gain * (a[j.encoder] - j.zero)) @ _translation(j.link)
                pts.append(t[:3, 3])
            pts.append((t @ _translation(finger.tip))[:3, 3])
            out.append(np.array(pts))
        return out


def load_exo(path: str | Path | None = None) -> ExoModel:
    """Read an exoskeleton description TOML (default: the project's `exo_hand.toml`)."""
    path = Path(path) if path is not None else DEFAULT_EXO
    doc, _ = read_toml(path, lambda why: ExoModelError(f"exo model {path}: {why}"))
    where = f"exo model {path}"
    mount = doc.get("palm_T_exo", {})
    palm_T_exo = urdf_transform(
        _vec(mount.get("xyz", [0, 0, 0]), f"{where}: palm_T_exo.xyz"),
        _vec(mount.get("rpy", [0, 0, 0]), f"{where}: palm_T_exo.rpy"),
    )
    docs = doc.get("finger", [])
    names = tuple(d.get("name") for d in docs)
    if names != FINGERS:
        raise ExoModelError(
            f"{where}: [[finger]] names are {names}; expected {FINGERS} in that order"
        )
    fingers = tuple(_finger(d, where) for d in docs)
    used = sorted(j.encoder for f in fingers for j in f.joints)
    if len(used) != len(set(used)):
        raise ExoModelError(f"{where}: an encoder drives two joints; give each joint its own")
    return ExoModel(fingers, palm_T_exo, path)


def _finger(doc: dict[str, Any], where: str) -> ExoFinger:
    name = doc["name"]
    base = urdf_transform(
        _vec(doc.get("base_xyz"), f"{where}: {name}.base_xyz"),
        _vec(doc.get("base_rpy", [0, 0, 0]), f"{where}: {name}.base_rpy"),
    )
    joints = []
    for k, j in enumerate(doc.get("joint", [])):
        at = f"{where}: {name} joint #{k + 1}"
        enc = j.get("encoder")
        if not isinstance(enc, int) or not 0 <= enc < N_ENCODERS:
            raise ExoModelError(f"{at}: encoder must be an index 0..{N_ENCODERS - 1}")
        axis = _vec(j.get("axis"), f"{at}.axis")
        if np.linalg.norm(axis) < 1e-9:
            raise ExoModelError(f"{at}: axis is zero; give a unit vector")
        joints.append(
            ExoJoint(
                str(j.get("name", f"{name}{k}")),
                enc,
                axis / np.linalg.norm(axis),
                float(j.get("gain", 1.0)),
                float(j.get("zero", 0.0)),
                _vec(j.get("link", [0, 0, 0]), f"{at}.link"),
            )
        )
    if not joints:
        raise ExoModelError(f"{where}: finger {name} has no [[finger.joint]]")
    return ExoFinger(name, base, tuple(joints), _vec(doc.get("tip", [0, 0, 0]), f"{where}: tip"))


def _vec(value: Any, where: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        v = np.empty(0)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ExoModelError(f"{where} must be 3 numbers, got {value!r}")
    return v


def _rigid(m: np.ndarray, name: str) -> np.ndarray:
    t = np.asarray(m, dtype=np.float64)
    r = t[:3, :3] if t.shape == (4, 4) else None
    if r is None or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise ValueError(f"{name} must be a 4x4 rigid transform")
    return t


def _translation(v: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = v
    return t
