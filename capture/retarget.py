"""Online retargeting during capture: exo angles -> fingertips -> 22 Sharpa joints.

The recorder's writer thread hands each exoskeleton sample to `OnlineRetargeter.submit`,
which only keeps the newest one; a worker thread runs the exo FK and the IK on it (fingertip
poses: positions and directions, the time since the last solved sample scaling the IK's
temporal term and rate limit) and queues the results, which the writer thread collects with
`drain()` and writes as derived channels.

A frame whose solve fails keeps the best posture found and hands ipopt the rest in a worker
process (`SharpaIK.background_fallback`), so no frame waits longer than its own solve. So
the IK never holds up recording: when it cannot keep up with the encoder rate it skips
samples (counted), and the raw encoders are in the file anyway for offline retargeting.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

from scipy.spatial.transform import Rotation

from uvta.archive.schema import PosesInFrame, SharpaJoints, set_time
from uvta.archive.topics import FINGERTIPS, SHARPA_JOINTS
from uvta.drivers.base import ExoReading, Sample
from uvta.ik.exo_retarget import ExoRetargeter, Retargeted


class OnlineRetargeter:
    """Latest-sample-only exo FK + IK on its own thread."""

    def __init__(self, exo_model: Any, ik: Any, max_rate_hz: float = 100.0) -> None:
        self._solve = ExoRetargeter(exo_model, ik)
        self._ik = ik
        # The live view and the episode need the hand at a viewing rate, not at 500 Hz;
        # offline retargeting of the raw encoders gives every sample when wanted.
        self._min_interval_s = 1.0 / max_rate_hz
        self._cond = threading.Condition()
        self._latest: tuple[Sample, int] | None = None
        self._out: deque[Retargeted] = deque()
        self._stop = False
        self.skipped = 0  # samples replaced by a newer one before the worker got to them
        self.solved = 0
        self.cpu_s = 0.0
        self.joint_names: tuple[str, ...] = tuple(ik.joint_names)
        self._thread = threading.Thread(target=self._run, name="retarget", daemon=True)
        self._thread.start()

    def submit(self, sample: Sample, capture_ns: int) -> None:
        """Offer an exo sample (writer thread); never blocks on the solver."""
        if not isinstance(sample.payload, ExoReading):
            return
        with self._cond:
            if self._latest is not None:
                self.skipped += 1
            self._latest = (sample, capture_ns)
            self._cond.notify()

    def drain(self) -> list[Retargeted]:
        """Results finished since the last call (writer thread)."""
        out = []
        while self._out:
            out.append(self._out.popleft())
        return out

    def close(self) -> None:
        """Stop the worker after its current solve."""
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(timeout=5)

    def _run(self) -> None:
        t_cpu = time.thread_time()
        next_t = time.monotonic()
        self._solve.reset()
        # A failed frame never waits for ipopt: it runs in a worker process meanwhile.
        self._ik.background_fallback = True
        while True:
            wait = next_t - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            next_t = max(next_t + self._min_interval_s, time.monotonic())
            with self._cond:
                while self._latest is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    self._ik.background_fallback = False
                    return
                sample, capture_ns = self._latest  # type: ignore[misc]
                self._latest = None
            self._out.append(self._solve(sample.payload.angles, capture_ns, sample.seq))
            self.solved += 1
            self.cpu_s = time.thread_time() - t_cpu


def messages(r: Retargeted, joint_names: tuple[str, ...]) -> list[tuple[str, Any]]:
    """The derived messages of one result: (topic, message)."""
    tips = PosesInFrame(frame_id="palm")
    set_time(tips.timestamp, r.capture_ns)
    quats = Rotation.from_matrix(r.poses[:, :3, :3]).as_quat()
    for m, (x, y, z, w) in zip(r.poses, quats, strict=True):
        pose = tips.poses.add()
        pose.position.x, pose.position.y, pose.position.z = (float(v) for v in m[:3, 3])
        pose.orientation.x, pose.orientation.y = float(x), float(y)
        pose.orientation.z, pose.orientation.w = float(z), float(w)
    st = r.status
    joints = SharpaJoints(
        source_seq=r.source_seq,
        names=list(joint_names),
        positions=[float(v) for v in r.q],
        success=bool(st.success),
        method=str(st.method),
        fallback=bool(st.fallback),
        iterations=int(st.iterations),
        tip_error_m=[float(v) for v in st.tip_error],
        solve_time_s=float(st.time_s),
        out_of_reach_m=[float(v) for v in st.out_of_reach],
        direction_error_rad=[float(v) for v in st.direction_error],
    )
    set_time(joints.timestamp, r.capture_ns)
    return [(FINGERTIPS, tips), (SHARPA_JOINTS, joints)]
