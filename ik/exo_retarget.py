"""One stream of exo angles -> fingertip poses -> Sharpa joints, with the time between solved
samples as the IK's `dt`: what every retargeting path (online capture, `uvta-retarget`, the
live view, training's fallback) runs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

MIN_DT_S = 1e-3  # two samples stamped (nearly) alike still count as a millisecond apart


@dataclass(frozen=True)
class Retargeted:
    """One retargeted exo sample, ready to be written."""

    capture_ns: int  # capture time of the exo sample (epoch ns)
    source_seq: int
    poses: np.ndarray  # (5, 4, 4) fingertip poses in the palm frame
    q: np.ndarray  # (22,)
    status: Any  # ik.SolveStatus


class ExoRetargeter:
    """Exo samples -> fingertip poses (positions and directions) -> Sharpa joints, the capture
    time since the last solve as the IK's `dt`, so the temporal term and the rate limit see
    real time."""

    def __init__(self, exo_model: Any, ik: Any) -> None:
        self.exo = exo_model
        self.ik = ik
        self._last_ns: int | None = None

    def reset(self) -> None:
        """A new stream: the next sample starts cold, not from a stale posture."""
        self.ik.reset()
        self._last_ns = None

    def __call__(self, angles: Any, capture_ns: int, seq: int = 0) -> Retargeted:
        poses = self.exo.fingertip_poses(np.asarray(angles, dtype=float))
        q = self.ik.solve(poses, dt=frame_dt(self._last_ns, capture_ns))
        self._last_ns = capture_ns
        return Retargeted(capture_ns, seq, poses, q, self.ik.status)


def frame_dt(last_ns: int | None, now_ns: int) -> float | None:
    """Seconds between two solved samples for the IK; None for the first of a stream."""
    if last_ns is None:
        return None
    # Clamped: after a long gap the old posture counts little and the rate limit is loose.
    return min(max((now_ns - last_ns) * 1e-9, MIN_DT_S), 1.0)
