"""Reading a recorded calibration episode: wrist images, tracker poses, exo and FSR streams.

Episodes are the MCAP files `uvta-capture` writes (topic names in `uvta.archive.topics`); the
protobuf messages decode from the schemas inside the file. Times are the messages' capture
timestamps (epoch ns), which all streams share.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from uvta.archive.reader import ArchiveError, open_episode
from uvta.archive.topics import CAMERA_IMAGE, EXO, FSR, tracker_pose_topic
from uvta.rig_calibration import CalibrationError


@dataclass
class PoseTrack:
    """One tracker's poses: times (N,) epoch ns and 4x4 transforms (N, 4, 4)."""

    topic: str
    t_ns: np.ndarray
    T: np.ndarray
    frame_id: str = ""


def _time_ns(msg: Any, fallback: int) -> int:
    ts = getattr(msg, "timestamp", None)
    ns = int(ts.seconds) * 1_000_000_000 + int(ts.nanos) if ts is not None else 0
    return ns or fallback


class Episode:
    """A calibration episode, read topic by topic through the archive reader."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        try:
            self._episode = open_episode(self.path)
        except ArchiveError as e:
            raise CalibrationError(f"--episode {e}") from None
        self.message_counts = {t: info.count for t, info in self._episode.topics().items()}
        self._cache: dict[str, list[tuple[int, Any]]] = {}

    @property
    def input_id(self) -> str:
        """`name sha256:<16 hex>`: which file a result came from, exactly."""
        h = hashlib.sha256()
        with open(self.path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        return f"{self.path.name} sha256:{h.hexdigest()[:16]}"

    def count(self, topic: str) -> int:
        """Messages on `topic` (0 when the episode does not have it)."""
        return self.message_counts.get(topic, 0)

    def preload(self, topics: list[str]) -> None:
        """Read several topics in one pass over the file (each pass decompresses it all)."""
        todo = [t for t in topics if t not in self._cache and self.count(t)]
        if todo:
            self._cache.update(self._read(todo))

    def _read(self, topics: list[str]) -> dict[str, list[tuple[int, Any]]]:
        got: dict[str, list[tuple[int, Any]]] = {t: [] for t in topics}
        try:
            for m in self._episode.messages(topics):
                got[m.topic].append((_time_ns(m.message, m.publish_time_ns), m.message))
        except ArchiveError as e:
            raise CalibrationError(f"--episode {e}") from None
        return got

    def messages(self, topic: str) -> Iterator[tuple[int, Any]]:
        """(capture time ns, decoded message) of `topic`, in log-time order."""
        if topic not in self._cache:
            return iter(self._read([topic])[topic])
        return iter(self._cache[topic])

    def require(self, topic: str, what: str, fix: str) -> None:
        """One-line error when the episode has no message on `topic`."""
        if self.count(topic) == 0:
            raise CalibrationError(f"--episode {self.path.name}: no {what} ({topic}); {fix}")

    def images(self, topic: str = CAMERA_IMAGE) -> Iterator[tuple[int, bytes]]:
        """(capture time ns, JPEG bytes) of the wrist camera."""
        self.require(topic, "camera images", "record the calibration with the camera on")
        for t, msg in self.messages(topic):
            yield t, bytes(msg.data)

    def poses(self, role: str) -> PoseTrack:
        """The poses of tracker `role` ("reference" or "wrist") in the tracking frame."""
        topic = tracker_pose_topic(role)
        self.require(
            topic, f"{role} tracker poses", f"record the calibration with the {role} tracker on"
        )
        times, mats, frame = [], [], ""
        for t, msg in self.messages(topic):
            p, q = msg.pose.position, msg.pose.orientation
            m = np.eye(4)
            m[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
            m[:3, 3] = p.x, p.y, p.z
            times.append(t)
            mats.append(m)
            frame = msg.frame_id
        order = np.argsort(times, kind="stable")
        return PoseTrack(topic, np.asarray(times, np.int64)[order], np.asarray(mats)[order], frame)

    def exo_counts(self) -> tuple[np.ndarray, np.ndarray]:
        """Times (N,) and raw 14-bit encoder counts (N, 22) of the exoskeleton."""
        self.require(EXO, "exoskeleton samples", "record with the exoskeleton connected")
        rows = [(t, list(m.counts)) for t, m in self.messages(EXO)]
        return np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows], np.int64)

    def fsr_counts(self) -> tuple[np.ndarray, np.ndarray]:
        """Times (N,) and ADC counts (N, 20) of the fingertip FSR board."""
        self.require(FSR, "FSR samples", "record with the FSR board connected")
        rows = [(t, list(m.counts)) for t, m in self.messages(FSR)]
        return np.array([r[0] for r in rows], np.int64), np.array([r[1] for r in rows], np.int64)
