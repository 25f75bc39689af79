"""Episode topics: names, and the conversion of driver samples into their messages.

Topic names are part of the archive format (README "Episode files"); keep them stable.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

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


# Robot episodes (README "Robot episodes"): what a teleoperation log converts into.
ROBOT_EE_POSE = "/robot/arm/ee_pose"  # foxglove.PoseInFrame, measured wrist (end effector)
ROBOT_EE_COMMAND = "/robot/arm/ee_command"  # foxglove.PoseInFrame, commanded wrist target
ROBOT_HAND_STATE = "/robot/hand/joint_state"  # uvta.SharpaJoints, measured 22 joints
ROBOT_HAND_COMMAND = "/robot/hand/joint_command"  # uvta.SharpaJoints, commanded 22 joints


def robot_deformation_topic(finger: str) -> str:
    """`/robot/tactile/<finger>/deformation`: foxglove.RawImage of one Wave fingertip."""
    return f"/robot/tactile/{finger}/deformation"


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


def fill_pose(pose: Any, position: np.ndarray, quaternion: np.ndarray) -> None:
    """Set a foxglove Pose from a position and an x, y, z, w quaternion."""
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
    o = pose.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in quaternion)


def fill_transform(
    tf: Any, parent: str, child: str, m: np.ndarray, time_ns: int, q: np.ndarray | None = None
) -> None:
    """Set a foxglove FrameTransform from a 4x4 (its quaternion given, or derived)."""
    set_time(tf.timestamp, time_ns)
    tf.parent_frame_id, tf.child_frame_id = parent, child
    tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in m[:3, 3])
    r = tf.rotation
    r.x, r.y, r.z, r.w = (float(v) for v in (matrix_quat(m) if q is None else q))


# Closed-form rotation conversions: scipy's Rotation costs ~0.1 ms a call, and the writer
# thread converts every tracker pose (500 a second).
def _pose_matrix(p: TrackerPose) -> np.ndarray:
    x, y, z, w = (float(v) for v in p.quaternion)
    n = x * x + y * y + z * z + w * w
    s = 2.0 / n if n > 0 else 0.0
    m = np.array(
        [
            [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w), p.position[0]],
            [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w), p.position[1]],
            [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y), p.position[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    return m


def matrix_quat(m: np.ndarray) -> np.ndarray:
    """x, y, z, w of the rotation part of a 4x4 (Shepperd's method, w >= 0)."""
    r = m[:3, :3]
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4, (r[1, 0] - r[0, 1]) / s]
    q = np.array(q)
    return -q if q[3] < 0 else q


class MessageBuilder:
    """Turns samples into episode messages; keeps the state the /tf stream needs.

    `world` is the reference tracker's frame; the wrist pose in it is
    reference^-1 * wrist_tracker * (wrist_T_tracker)^-1, and the camera sits at the
    calibrated wrist_T_camera.
    """

    def __init__(self, wrist_T_tracker: np.ndarray, wrist_T_camera: np.ndarray) -> None:
        self._tracker_T_wrist = np.linalg.inv(wrist_T_tracker)
        self._wrist_T_camera = np.asarray(wrist_T_camera, dtype=float)
        self._camera_q = matrix_quat(self._wrist_T_camera)  # constant: convert once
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
        fill_pose(pose.pose, p.position, p.quaternion)
        yield Out(tracker_pose_topic(p.role), pose)
        m = _pose_matrix(p)
        if p.role == "reference":
            self._lighthouse_T_reference = m
        elif p.role == "wrist" and self._lighthouse_T_reference is not None:
            self.world_T_wrist = np.linalg.solve(self._lighthouse_T_reference, m) @ (
                self._tracker_T_wrist
            )
            tfs = FrameTransforms()
            fill_transform(tfs.transforms.add(), WORLD, WRIST, self.world_T_wrist, time_ns)
            fill_transform(
                tfs.transforms.add(), WRIST, CAMERA, self._wrist_T_camera, time_ns, self._camera_q
            )
            yield Out(TF, tfs)
