"""A simulated calibration episode: the board fixed on the table, the wrist moving around it.

The camera dwells at a series of viewpoints and moves between them; both trackers report
noisy poses at their rate, one stretch of wrist tracking is lost, and every stream is written
with the topics and messages `uvta-capture` writes, through the same episode writer.
Ground truth: the lens (`FisheyeIntrinsics.default`), the board pose in the reference frame
and the hand-eye transform of the simulated rig (`uvta.sim.scene`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from uvta.archive.schema import CompressedImage, PoseInFrame, TrackerSample, set_time
from uvta.archive.topics import (
    CAMERA,
    CAMERA_IMAGE,
    LIGHTHOUSE,
    tracker_pose_topic,
    tracker_raw_topic,
)
from uvta.archive.writer import EpisodeWriter
from uvta.calibration.charuco import BoardSpec
from uvta.sim.calibration_views import BoardRenderer, ViewSampler, rigid
from uvta.sim.fisheye_render import FisheyeIntrinsics
from uvta.sim.scene import LIGHTHOUSE_T_REFERENCE, WRIST_T_CAMERA, WRIST_T_TRACKER

T0_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z
SERIALS = {"reference": "LHR-5EED0001", "wrist": "LHR-5EED0002"}
#: The board lies printed side up on the table: board x along world x, board z (into the
#: board) straight down.
REFERENCE_T_BOARD = rigid(np.diag([1.0, -1.0, -1.0]), np.array([0.30, 0.10, 0.0]))


@dataclass(frozen=True)
class SimEpisodeConfig:
    """What the simulated calibration session does."""

    board: BoardSpec = field(default_factory=BoardSpec)
    width: int = 640
    height: int = 480
    viewpoints: int = 16
    dwell_s: float = 0.4  # held still at each viewpoint
    move_s: float = 0.3  # between viewpoints
    camera_fps: float = 10.0
    tracker_hz: float = 100.0
    position_noise_m: float = 0.0005  # per axis, per tracker sample
    rotation_noise_deg: float = 0.1  # per axis, per tracker sample
    lost_viewpoint: int | None = 2  # wrist tracking lost while dwelling here
    trackers: bool = True  # False: an episode without tracker poses
    seed: int = 0
    noise: float = 2.0  # image sensor noise, grey levels


@dataclass
class SimEpisodeTruth:
    """What the episode was made from."""

    intrinsics: FisheyeIntrinsics
    tracker_T_camera: np.ndarray
    reference_T_board: np.ndarray
    lighthouse_T_reference: np.ndarray
    frame_kinds: list[str]  # per image: "still", "moving" or "lost"


def true_tracker_T_camera() -> np.ndarray:
    """The simulated rig's camera pose in the wrist tracker frame."""
    return np.linalg.inv(WRIST_T_TRACKER) @ WRIST_T_CAMERA


class _Trajectory:
    """board_T_camera over time: dwell, smooth move, dwell, ..."""

    def __init__(self, keyframes: list[np.ndarray], dwell: float, move: float) -> None:
        self.keys, self.dwell, self.move = keyframes, dwell, move
        self.duration = len(keyframes) * dwell + (len(keyframes) - 1) * move

    def at(self, t: float) -> tuple[np.ndarray, str]:
        period = self.dwell + self.move
        j = min(int(t // period), len(self.keys) - 1)
        s = t - j * period
        if s <= self.dwell or j == len(self.keys) - 1:
            return self.keys[j], "still"
        u = (s - self.dwell) / self.move
        u = u * u * (3 - 2 * u)
        a, b = self.keys[j], self.keys[j + 1]
        rot = Slerp([0.0, 1.0], Rotation.from_matrix([a[:3, :3], b[:3, :3]]))(u)
        return rigid(rot.as_matrix(), a[:3, 3] + u * (b[:3, 3] - a[:3, 3])), "moving"

    def viewpoint(self, t: float) -> int:
        return min(int(t // (self.dwell + self.move)), len(self.keys) - 1)


def _noisy(T: np.ndarray, rng: np.random.Generator, pos_m: float, rot_deg: float) -> np.ndarray:
    out = T.copy()
    out[:3, :3] = (
        Rotation.from_rotvec(rng.normal(0, np.deg2rad(rot_deg), 3)).as_matrix() @ T[:3, :3]
    )
    out[:3, 3] += rng.normal(0, pos_m, 3)
    return out


def _pose_message(T: np.ndarray, t_ns: int) -> PoseInFrame:
    msg = PoseInFrame(frame_id=LIGHTHOUSE)
    set_time(msg.timestamp, t_ns)
    p, q = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) for v in T[:3, 3])
    q.x, q.y, q.z, q.w = (float(v) for v in Rotation.from_matrix(T[:3, :3]).as_quat())
    return msg


def sim_episode(path: Path, config: SimEpisodeConfig | None = None) -> SimEpisodeTruth:
    """Write a calibration episode to `path` (a new .mcap file) and return its ground truth."""
    cfg = config or SimEpisodeConfig()
    rng = np.random.default_rng(cfg.seed)
    intr = FisheyeIntrinsics.default(cfg.width, cfg.height)
    renderer = BoardRenderer(cfg.board, intr, supersample=2)
    sampler = ViewSampler()
    keys = [
        np.linalg.inv(sampler.pose(rng, cfg.board, intr, cell=(j * 4) % 9))
        for j in range(cfg.viewpoints)
    ]
    traj = _Trajectory(keys, cfg.dwell_s, cfg.move_s)
    camera_T_tracker = np.linalg.inv(true_tracker_T_camera())
    events: list[tuple[int, int, str, object]] = []  # (log time, order, topic, message)

    def wrist_pose(t: float) -> np.ndarray:
        board_T_camera, _ = traj.at(t)
        return LIGHTHOUSE_T_REFERENCE @ REFERENCE_T_BOARD @ board_T_camera @ camera_T_tracker

    kinds = []
    for i in range(int(traj.duration * cfg.camera_fps) + 1):
        t = i / cfg.camera_fps
        board_T_camera, kind = traj.at(t)
        lost = cfg.lost_viewpoint is not None and traj.viewpoint(t) == cfg.lost_viewpoint
        kinds.append("lost" if lost and kind == "still" else kind)
        blur = 6.0 if kind == "moving" else 0.0
        img = renderer.render(np.linalg.inv(board_T_camera), rng, 0.6, cfg.noise, blur)
        ok, jpeg = cv2.imencode(
            ".jpg", cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92]
        )
        assert ok
        t_ns = T0_NS + round(t * 1e9)
        msg = CompressedImage(frame_id=CAMERA, data=jpeg.tobytes(), format="jpeg")
        set_time(msg.timestamp, t_ns)
        events.append((t_ns + 15_000_000, 0, CAMERA_IMAGE, msg))  # arrives 15 ms later
    if cfg.trackers:
        seq = {"reference": 0, "wrist": 0}
        for k in range(int(traj.duration * cfg.tracker_hz) + 1):
            t = k / cfg.tracker_hz
            t_ns = T0_NS + round(t * 1e9)
            lost = cfg.lost_viewpoint is not None and traj.viewpoint(t) == cfg.lost_viewpoint
            lost = lost and traj.at(t)[1] == "still"
            for role, T in (("reference", LIGHTHOUSE_T_REFERENCE), ("wrist", wrist_pose(t))):
                tracking = not (role == "wrist" and lost)
                raw = TrackerSample(
                    seq=seq[role],
                    device_time_ns=t_ns - T0_NS,
                    serial=SERIALS[role],
                    tracking=tracking,
                )
                set_time(raw.timestamp, t_ns)
                seq[role] += 1
                events.append((t_ns + 2_000_000, 1, tracker_raw_topic(role), raw))
                if tracking:
                    noisy = _noisy(T, rng, cfg.position_noise_m, cfg.rotation_noise_deg)
                    events.append(
                        (t_ns + 2_000_000, 1, tracker_pose_topic(role), _pose_message(noisy, t_ns))
                    )
    writer = EpisodeWriter(Path(path))
    try:
        writer.add_metadata(
            "uvta.session",
            {
                "task": "calibration",
                "episode": Path(path).stem,
                "embodiment": "human",
                "simulated": "true",
            },
        )
        for log_ns, _, topic, msg in sorted(events, key=lambda e: (e[0], e[1])):
            writer.write(topic, msg, log_ns, msg.timestamp.seconds * 10**9 + msg.timestamp.nanos)
    finally:
        writer.close()
    return SimEpisodeTruth(
        intr,
        true_tracker_T_camera(),
        REFERENCE_T_BOARD.copy(),
        LIGHTHOUSE_T_REFERENCE.copy(),
        kinds,
    )
