"""Episode topics: names, and the conversion of driver samples into their messages.

Topic names are part of the archive format (README "Episode files"); keep them stable.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from capture.schema import (
    CompressedImage,
    ExoSample,
    FrameTransforms,
    FsrSample,
    PoseInFrame,
    TrackerSample,
    set_time,
)
from drivers.base import CameraFrame, ExoReading, FsrReading, Sample, TrackerPose

CAMERA_IMAGE = "/camera/wrist/image"
FSR = "/tactile/fsr"
EXO = "/exo/encoders"
TF = "/tf"
DIAGNOSTICS = "/diagnostics"


def tracker_pose_topic(role: str) -> str:
    """`/tracker/<role>/pose`: foxglove.PoseInFrame in the tracking system's frame."""
    return f"/tracker/{role}/pose"


def tracker_raw_topic(role: str) -> str:
    """`/tracker/<role>/raw`: seq, device time, serial and tracking flag of each pose."""
    return f"/tracker/{role}/raw"


# Frame names (DESIGN.md section 8).
LIGHTHOUSE, WORLD, WRIST, CAMERA = "lighthouse", "world", "wrist", "camera"


@dataclass(frozen=True)
class Out:
    """One message to write."""

    topic: str
    message: Any


def _fill_pose(pose: Any, position: np.ndarray, quaternion: np.ndarray) -> None:
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
    o = pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in quaternion)


def _fill_transform(tf: Any, parent: str, child: str, m: np.ndarray, time_ns: int) -> None:
    set_time(tf.timestamp, time_ns)
    tf.parent_frame_id, tf.child_frame_id = parent, child
    tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in m[:3, 3])
    q = Rotation.from_matrix(m[:3, :3]).as_quat()
    r = tf.rotation
    r.x, r.y, r.z, r.w = (float(v) for v in q)


def _pose_matrix(p: TrackerPose) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(p.quaternion).as_matrix()
    m[:3, 3] = p.position
    return m


class MessageBuilder:
    """Turns samples into episode messages; keeps the state the /tf stream needs.

    `world` is the reference tracker's frame; the wrist pose in it is
    reference^-1 * wrist_tracker * (wrist_T_tracker)^-1, and the camera sits at the
    calibrated wrist_T_camera.
    """

    def __init__(self, wrist_T_tracker: np.ndarray, wrist_T_camera: np.ndarray) -> None:
        self._tracker_T_wrist = np.linalg.inv(wrist_T_tracker)
        self._wrist_T_camera = np.asarray(wrist_T_camera, dtype=float)
        self._lighthouse_T_reference: np.ndarray | None = None
        self.world_T_wrist: np.ndarray | None = None  # the latest, for live views

    def build(self, sample: Sample, time_ns: int) -> Iterator[Out]:
        """Messages for one sample stamped with its capture time (epoch ns)."""
        p = sample.payload
        dev_ns = sample.device_time_ns or 0
        if isinstance(p, FsrReading):
            m = FsrSample(seq=sample.seq, device_time_ns=dev_ns, counts=p.counts.tolist())
            set_time(m.timestamp, time_ns)
            yield Out(FSR, m)
        elif isinstance(p, ExoReading):
            m = ExoSample(
                seq=sample.seq,
                device_time_ns=dev_ns,
                sync_counter=p.sync_counter,
                angles=p.angles.tolist(),
                counts=p.counts.tolist(),
            )
            set_time(m.timestamp, time_ns)
            yield Out(EXO, m)
        elif isinstance(p, CameraFrame):
            m = CompressedImage(frame_id=CAMERA, data=p.jpeg, format="jpeg")
            set_time(m.timestamp, time_ns)
            yield Out(CAMERA_IMAGE, m)
        elif isinstance(p, TrackerPose):
            yield from self._tracker(sample, p, time_ns)
        else:
            raise TypeError(f"no topic for payload {type(p).__name__} of stream {sample.stream}")

    def _tracker(self, sample: Sample, p: TrackerPose, time_ns: int) -> Iterator[Out]:
        raw = TrackerSample(
            seq=sample.seq,
            device_time_ns=sample.device_time_ns or 0,
            serial=p.serial,
            tracking=p.tracking,
        )
        set_time(raw.timestamp, time_ns)
        yield Out(tracker_raw_topic(p.role), raw)
        if not p.tracking:
            return  # a pose without tracking is noise: keep the flag, not the pose
        pose = PoseInFrame(frame_id=LIGHTHOUSE)
        set_time(pose.timestamp, time_ns)
        _fill_pose(pose.pose, p.position, p.quaternion)
        yield Out(tracker_pose_topic(p.role), pose)
        m = _pose_matrix(p)
        if p.role == "reference":
            self._lighthouse_T_reference = m
        elif p.role == "wrist" and self._lighthouse_T_reference is not None:
            self.world_T_wrist = np.linalg.solve(self._lighthouse_T_reference, m) @ (
                self._tracker_T_wrist
            )
            tfs = FrameTransforms()
            _fill_transform(tfs.transforms.add(), WORLD, WRIST, self.world_T_wrist, time_ns)
            _fill_transform(tfs.transforms.add(), WRIST, CAMERA, self._wrist_T_camera, time_ns)
            yield Out(TF, tfs)
