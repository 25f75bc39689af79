"""From driver samples to episode messages: what the recorder writes for each sample.

Each device kind's conversion is its registry row's (capture.devices); the builder keeps the
state the /tf stream needs across tracker samples.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from uvta.archive.schema import FrameTransforms, PoseInFrame, TrackerSample, set_time
from uvta.archive.topics import (
    CAMERA,
    LIGHTHOUSE,
    TF,
    WORLD,
    WRIST,
    fill_pose,
    fill_transform,
    matrix_quat,
    tracker_pose_topic,
    tracker_raw_topic,
)
from uvta.capture.devices import Out, kind_of_payload
from uvta.drivers.base import Sample, TrackerPose

__all__ = ["MessageBuilder", "Out"]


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
        kind = kind_of_payload(sample.payload)
        if kind is None:
            name = type(sample.payload).__name__
            raise TypeError(f"no device kind for payload {name} of stream {sample.stream}")
        yield from kind.messages(self, sample, time_ns)

    def tracker(self, sample: Sample, time_ns: int) -> Iterator[Out]:
        """A tracker sample's raw and pose messages, and /tf once both trackers are seen."""
        p: TrackerPose = sample.payload  # type: ignore[assignment]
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
