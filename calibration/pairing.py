"""Tracker poses at image times: interpolation, and the pairs to leave out.

An image is paired with the wrist tracker pose interpolated at its capture time (linear in
position, slerp in rotation) between the two samples around it. Pairs are rejected when
those samples are far apart (tracking lost, a dropped stream) or when the wrist moves fast
(a small time error then becomes a large pose error, and the image smears).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from uvta.calibration.episode_io import PoseTrack


@dataclass(frozen=True)
class PairingConfig:
    """When an image and a tracker pose make a usable pair."""

    max_gap_s: float = 0.05  # the samples around the image time must be this close
    max_speed_m_s: float = 0.05  # wrist speed at the image time
    max_rate_deg_s: float = 10.0  # wrist rotation rate at the image time
    window_s: float = 0.1  # over which speed is measured


def interpolate(track: PoseTrack, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses (M, 4, 4) at times `t_ns` (M,) and the gap (s) between the samples around each.

    Outside the track the pose is NaN and the gap infinite.
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    n = len(track.t_ns)
    b = np.searchsorted(track.t_ns, t_ns, side="right")
    inside = (b > 0) & (b < n)
    b = np.clip(b, 1, max(n - 1, 1))
    a = b - 1
    out = np.full((len(t_ns), 4, 4), np.nan)
    gap = np.full(len(t_ns), np.inf)
    if n < 2 or not inside.any():
        return out, gap
    ta, tb = track.t_ns[a], track.t_ns[b]
    span = (tb - ta).astype(np.float64)
    u = np.where(span > 0, (t_ns - ta) / np.maximum(span, 1.0), 0.0)
    Ra = Rotation.from_matrix(track.T[a, :3, :3])
    Rb = Rotation.from_matrix(track.T[b, :3, :3])
    delta = (Ra.inv() * Rb).as_rotvec()
    R = Ra * Rotation.from_rotvec(delta * u[:, None])
    pos = track.T[a, :3, 3] + u[:, None] * (track.T[b, :3, 3] - track.T[a, :3, 3])
    out[inside] = np.eye(4)
    out[inside, :3, :3] = R.as_matrix()[inside]
    out[inside, :3, 3] = pos[inside]
    gap[inside] = span[inside] / 1e9
    return out, gap


def motion(track: PoseTrack, t_ns: np.ndarray, window_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s) and rotation rate (deg/s) of the tracker around times `t_ns`."""
    half = int(window_s * 0.5e9)
    before, _ = interpolate(track, np.asarray(t_ns) - half)
    after, _ = interpolate(track, np.asarray(t_ns) + half)
    speed = np.linalg.norm(after[:, :3, 3] - before[:, :3, 3], axis=1) / window_s
    rel = np.einsum("nji,njk->nik", before[:, :3, :3], after[:, :3, :3])
    cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    rate = np.degrees(np.arccos(cos)) / window_s
    return speed, rate


def pair(
    track: PoseTrack, t_ns: np.ndarray, config: PairingConfig | None = None
) -> tuple[np.ndarray, list[str]]:
    """Tracker poses at image times (NaN where rejected) and why each was rejected ('' kept)."""
    cfg = config or PairingConfig()
    poses, gap = interpolate(track, t_ns)
    speed, rate = motion(track, t_ns, cfg.window_s)
    reasons = []
    for g, s, r in zip(gap, speed, rate, strict=True):
        if not np.isfinite(g):
            reasons.append("no tracker pose around the image time")
        elif g > cfg.max_gap_s:
            reasons.append(f"tracker gap: {g * 1000:.0f} ms without a pose")
        elif not (s <= cfg.max_speed_m_s and r <= cfg.max_rate_deg_s):
            reasons.append(f"fast motion: {s * 1000:.0f} mm/s, {r:.0f} deg/s")
        else:
            reasons.append("")
    poses[[bool(x) for x in reasons]] = np.nan
    return poses, reasons


def static_pose(track: PoseTrack) -> tuple[np.ndarray, float, float]:
    """Mean pose of a tracker that should not move, and its spread (mm, deg; 95th pct)."""
    R = Rotation.from_matrix(track.T[:, :3, :3])
    mean_R = R.mean()
    pos = np.median(track.T[:, :3, 3], axis=0)
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = mean_R.as_matrix(), pos
    spread_mm = float(np.percentile(np.linalg.norm(track.T[:, :3, 3] - pos, axis=1), 95)) * 1000
    spread_deg = float(np.degrees(np.percentile((mean_R.inv() * R).magnitude(), 95)))
    return out, spread_mm, spread_deg
