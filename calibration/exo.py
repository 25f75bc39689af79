"""Exoskeleton encoder zero offsets and directions from a few reference hand poses.

The driver reads angle = direction * (wrap(count / 16384 * 2 pi) - zero) per joint
(`uvta.drivers.exo_codec.ExoCalibration`). With the hand held in poses whose joint angles are
known (flat, fist, ...), each joint's wrapped raw angles a_p and targets q_p give
direction = the sign under which a_p - direction * q_p agrees across poses, and zero = the
mean of a_p - direction * q_p. A joint the poses barely move keeps its prior direction.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uvta.drivers.exo_codec import COUNTS_PER_TURN, N_JOINTS, ExoCalibration, wrap_angle
from uvta.hand import JOINT_LOWER, JOINT_NAMES, JOINT_UPPER
from uvta.rig_calibration import CalibrationError


def _pose(**angles: float) -> np.ndarray:
    q = np.zeros(N_JOINTS)
    for name, value in angles.items():
        q[JOINT_NAMES.index(name)] = value
    return q


_FIST_FINGERS = {
    f"{f}_{j}": v
    for f in ("index", "middle", "ring", "little")
    for j, v in (("MCP_FE", 1.4), ("PIP", 1.6), ("DIP", 1.1))
}


@dataclass(frozen=True)
class ReferencePose:
    """A hand pose the operator holds, and the joint angles it means (rad, Sharpa order)."""

    name: str
    instruction: str
    angles: np.ndarray


REFERENCE_POSES = (
    ReferencePose(
        "flat",
        "lay the hand flat on the table: fingers straight and together, thumb alongside",
        _pose(),
    ),
    ReferencePose(
        "fist",
        "make a loose fist: fingers curled in, thumb resting over the middle phalanges",
        _pose(
            thumb_CMC_FE=0.9,
            thumb_CMC_AA=0.2,
            thumb_MCP_FE=0.8,
            thumb_IP=0.9,
            little_CMC=0.2,
            **_FIST_FINGERS,
        ),
    ),
    ReferencePose(
        "spread",
        "hand flat on the table, fingers spread as far as they go, thumb out to the side",
        _pose(
            thumb_CMC_AA=0.3,
            thumb_MCP_AA=0.25,
            index_MCP_AA=-0.3,
            middle_MCP_AA=-0.15,
            ring_MCP_AA=0.2,
            little_MCP_AA=0.3,
        ),
    ),
    ReferencePose(
        "thumb_in",
        "hand flat, fingers together, thumb folded across the palm towards the little finger",
        _pose(
            thumb_CMC_FE=1.5, thumb_CMC_AA=-0.3, thumb_MCP_FE=0.6, thumb_MCP_AA=-0.25, thumb_IP=0.5
        ),
    ),
)


def raw_angles(counts: np.ndarray) -> np.ndarray:
    """Wrapped encoder angles (rad, (-pi, pi]) of raw 14-bit counts."""
    return wrap_angle(np.asarray(counts, dtype=np.float64) * (2 * np.pi / COUNTS_PER_TURN))


def hold_angles(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Circular mean (rad) and spread (rad, std) per joint of counts held still (n, 22)."""
    a = raw_angles(counts)
    c = np.exp(1j * a).mean(axis=0)
    spread = np.sqrt(np.maximum(-2 * np.log(np.maximum(np.abs(c), 1e-12)), 0.0))
    return np.angle(c), spread


@dataclass(frozen=True)
class ExoSolveConfig:
    """When a joint counts as determined, and as badly fitting."""

    min_span_rad: float = 0.15  # the poses must move a joint this much to tell its direction
    max_residual_rad: float = 0.15  # worse fits are flagged


@dataclass
class ExoResult:
    """Zero offsets and directions, and how well the reference poses fit them."""

    zero: np.ndarray
    direction: np.ndarray
    residual: np.ndarray  # (poses, 22) rad: angle read with the result minus the target
    poses: list[str]
    determined: np.ndarray  # (22,) bool: direction decided by the poses (not the prior)
    warnings: list[str] = field(default_factory=list)

    def calibration(self) -> ExoCalibration:
        """The driver's calibration object."""
        return ExoCalibration(zero=self.zero, direction=self.direction)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready section of the rig calibration."""
        return {
            "joints": list(JOINT_NAMES),
            "zero": [float(z) for z in self.zero],
            "direction": [int(d) for d in self.direction],
            "poses": self.poses,
            "max_residual_rad": [float(r) for r in np.max(np.abs(self.residual), axis=0)],
            "direction_from_prior": [JOINT_NAMES[j] for j in np.flatnonzero(~self.determined)],
            "warnings": self.warnings,
        }


def solve_exo(
    measured: dict[str, np.ndarray],
    poses: tuple[ReferencePose, ...] = REFERENCE_POSES,
    prior_direction: np.ndarray | None = None,
    config: ExoSolveConfig | None = None,
) -> ExoResult:
    """Zero offsets and directions from the wrapped raw angles (22,) held in named poses."""
    cfg = config or ExoSolveConfig()
    used = [p for p in poses if p.name in measured]
    if len(used) < 2:
        raise CalibrationError(
            f"exo: {len(used)} reference pose measured; need at least two of "
            + ", ".join(p.name for p in poses)
        )
    a = np.array([np.asarray(measured[p.name], float) for p in used])  # (P, 22)
    q = np.array([p.angles for p in used])
    prior = np.ones(N_JOINTS) if prior_direction is None else np.sign(prior_direction)
    determined = (q.max(0) - q.min(0)) >= cfg.min_span_rad
    zero, direction = np.zeros(N_JOINTS), prior.astype(float).copy()
    residual = np.zeros_like(a)
    warnings = []
    for j in range(N_JOINTS):
        best = None
        for s in (1.0, -1.0) if determined[j] else (prior[j],):
            # unwrap each pose's zero estimate next to the first, then average
            z = a[:, j] - s * q[:, j]
            z = z[0] + wrap_angle(z - z[0])
            zj = wrap_angle(np.mean(z))
            r = wrap_angle(s * (a[:, j] - zj) - q[:, j])
            if best is None or np.sum(r**2) < np.sum(best[2] ** 2):
                best = (s, zj, r)
        direction[j], zero[j], residual[:, j] = best
        name = JOINT_NAMES[j]
        worst = int(np.argmax(np.abs(best[2])))
        if abs(best[2][worst]) > cfg.max_residual_rad:
            warnings.append(
                f"{name}: off by {np.degrees(best[2][worst]):.0f} deg in pose "
                f"'{used[worst].name}' (hand not in the pose, or a slipping encoder?)"
            )
        # The driver does not unwrap: the joint's whole range must read without a 2 pi jump.
        raw_range = zero[j] + direction[j] * np.array([JOINT_LOWER[j], JOINT_UPPER[j]])
        if raw_range.min() <= -np.pi or raw_range.max() > np.pi:
            warnings.append(
                f"{name}: the encoder wraps inside the joint's range (raw "
                f"{raw_range.min():.2f}..{raw_range.max():.2f} rad); turn its magnet so that "
                "the flat hand reads near zero"
            )
    if (~determined).any():
        warnings.append(
            "direction kept from the prior for "
            + ", ".join(JOINT_NAMES[j] for j in np.flatnonzero(~determined))
            + " (the poses barely move them)"
        )
    return ExoResult(zero, direction, residual, [p.name for p in used], determined, warnings)
