"""Episode topics: names, and the conversion of driver samples into their messages.

Topic names are part of the archive format (README "Episode files"); keep them stable.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from uvta.archive.schema import (
    set_time,
)


def camera_image_topic(name: str) -> str:
    """`/camera/<name>/image`: foxglove.CompressedImage of one named camera of the rig."""
    return f"/camera/{name}/image"


CAMERA_IMAGE = camera_image_topic("wrist")  # the wrist camera, which training reads
FSR = "/tactile/fsr"
EXO = "/exo/encoders"
TF = "/tf"
DIAGNOSTICS = "/diagnostics"
# Derived from the exo by retargeting (online or `uvta-retarget`), README "Episode files".
FINGERTIPS = "/hand/fingertips"  # foxglove.PosesInFrame, palm frame
SHARPA_JOINTS = "/hand/sharpa/joints"  # uvta.SharpaJoints
#: channel metadata marking derived topics and what they come from
DERIVED_METADATA = {"derived": "true", "source": EXO}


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


# Frame names (docs/conventions.md).
LIGHTHOUSE, WORLD, WRIST, CAMERA = "lighthouse", "world", "wrist", "camera"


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
