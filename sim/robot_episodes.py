"""Simulated robot demonstrations: teleoperation episodes of the Sharpa North arm and Wave hand.

`uvta-capture --task T --sim --robot` writes episodes in the robot contract (README "Robot
episodes") from the same scripted task as the human rig, with the fixed scene and start pose
of robot data collection: one demonstration per episode, only whether the cup is full varies.
The operator's teleoperation commands are the scene's motion; the robot reaches each command
`follow_lag_s` (1/30 s) later, and the camera and fingertip sensors observe the robot as it is.

There is no robot wire protocol to emulate here (a lab converts its own teleop logs into
this contract), so episodes are written as fast as they can be rendered, not in real time;
timestamps are what a live recording would carry.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from uvta.sim.scene import WRIST_T_CAMERA, Scene, SceneConfig

from uvta.archive.schema import (
    CompressedImage,
    FrameTransforms,
    PoseInFrame,
    RawImage,
    SharpaJoints,
    set_time,
)
from uvta.archive.topics import (
    CAMERA,
    CAMERA_IMAGE,
    ROBOT_EE_COMMAND,
    ROBOT_EE_POSE,
    ROBOT_HAND_COMMAND,
    ROBOT_HAND_STATE,
    TF,
    WORLD,
    WRIST,
    fill_pose,
    fill_transform,
    matrix_quat,
    robot_deformation_topic,
)
from uvta.archive.writer import EpisodeWriter
from uvta.hand import FINGERS, JOINT_NAMES

_NS = 1_000_000_000


@dataclass(frozen=True)
class RobotSimOptions:
    """Rates and formats of the simulated robot's logs."""

    seed: int = 0
    duration_s: float = 8.0  # one cycle of the scripted task is 8 s
    camera_fps: int = 30
    camera_width: int = 640
    camera_height: int = 480
    tactile_hz: int = 30
    control_hz: int = 100
    follow_lag_s: float = 1.0 / 30.0  # the arm and hand reach a command this much later
    # Delivery latency of each log stream (log time - capture time), ns.
    latency_ns: dict[str, int] = field(
        default_factory=lambda: {"camera": 8_000_000, "tactile": 3_000_000, "control": 500_000}
    )


@dataclass(frozen=True)
class RobotEpisode:
    """What one written robot episode holds."""

    path: Path
    duration_s: float
    counts: dict[str, int]
    file_bytes: int
    full: bool


def _scene(options: RobotSimOptions) -> Scene:
    return Scene(SceneConfig(seed=options.seed, fixed_layout=True))


def _pose_msg(frame: str, m: np.ndarray, ns: int) -> Any:
    msg = PoseInFrame(frame_id=frame)
    set_time(msg.timestamp, ns)
    fill_pose(msg.pose, m[:3, 3], matrix_quat(m))
    return msg


def _joints_msg(q: np.ndarray, ns: int, seq: int) -> Any:
    msg = SharpaJoints(
        source_seq=seq, names=list(JOINT_NAMES), positions=[float(v) for v in q], success=True
    )
    msg.method = "teleop"
    set_time(msg.timestamp, ns)
    return msg


def _messages(options: RobotSimOptions, t0_ns: int) -> list[tuple[int, int, str, Any]]:
    """Every message of one episode as (log ns, capture ns, topic, message)."""
    from uvta.sim.camera_emulator import RenderedSource
    from uvta.sim.wave_tactile import MAP_HEIGHT, MAP_WIDTH, WaveTactileEmulator

    scene = _scene(options)
    lag = options.follow_lag_s
    lat = options.latency_ns
    rng = np.random.default_rng([options.seed, 21])
    out: list[tuple[int, int, str, Any]] = []

    def add(kind: str, t: float, topic: str, msg: Any) -> None:
        ns = t0_ns + round(t * _NS)
        out.append((ns + lat[kind], ns, topic, msg))

    camera = RenderedSource(scene, options.camera_width, options.camera_height, options.camera_fps)
    for k in range(int(options.duration_s * options.camera_fps)):
        t = k / options.camera_fps
        msg = CompressedImage(frame_id=CAMERA, data=camera.render_jpeg(max(t - lag, 0.0)))
        msg.format = "jpeg"
        set_time(msg.timestamp, t0_ns + round(t * _NS))
        add("camera", t, CAMERA_IMAGE, msg)
    sensors = WaveTactileEmulator(options.seed)
    for k in range(int(options.duration_s * options.tactile_hz)):
        t = k / options.tactile_hz
        maps = sensors.maps(scene.contact_force(max(t - lag, 0.0)))
        for finger in FINGERS:
            img = RawImage(frame_id=f"{finger}_tip", width=MAP_WIDTH, height=MAP_HEIGHT)
            img.encoding, img.step, img.data = "mono8", MAP_WIDTH, maps[finger].tobytes()
            set_time(img.timestamp, t0_ns + round(t * _NS))
            add("tactile", t, robot_deformation_topic(finger), img)
    cam_q = matrix_quat(WRIST_T_CAMERA)
    for k in range(int(options.duration_s * options.control_hz)):
        t = k / options.control_hz
        ns = t0_ns + round(t * _NS)
        command_pose, command_q = scene.wrist_pose(t), scene.joints(t)
        state_pose = scene.wrist_pose(max(t - lag, 0.0))
        state_pose[:3, 3] += rng.normal(0.0, 2e-4, 3)  # the arm's tracking error
        state_q = scene.joints(max(t - lag, 0.0)) + rng.normal(0.0, 2e-3, 22)
        add("control", t, ROBOT_EE_COMMAND, _pose_msg(WORLD, command_pose, ns))
        add("control", t, ROBOT_EE_POSE, _pose_msg(WORLD, state_pose, ns))
        add("control", t, ROBOT_HAND_COMMAND, _joints_msg(command_q, ns, k))
        add("control", t, ROBOT_HAND_STATE, _joints_msg(state_q, ns, k))
        tfs = FrameTransforms()
        fill_transform(tfs.transforms.add(), WORLD, WRIST, state_pose, ns)
        fill_transform(tfs.transforms.add(), WRIST, CAMERA, WRIST_T_CAMERA, ns, cam_q)
        add("control", t, TF, tfs)
    out.sort(key=lambda m: (m[0], m[1]))
    return out


def session_metadata(
    options: RobotSimOptions, task: str, episode_id: str, operator: str, started: str
) -> dict[str, dict[str, str]]:
    """The `uvta.session` and `uvta.calibration` records of a simulated robot episode."""
    from uvta.version import software_version

    rig = {"source": "simulated robot (Sharpa North arm, Sharpa Wave hand)", **asdict(options)}
    session = {
        "task": task,
        "episode_id": episode_id,
        "operator": operator,
        "glove": "none",
        "embodiment": "robot",
        "software_version": software_version(),
        "start_time": started,
        "rig": json.dumps(rig, sort_keys=True),
        "calibrated": "true",
        "calibration_id": "robot-sim",
    }
    calibration = {
        "status": "calibrated",
        "calibration_id": "robot-sim",
        "wrist_T_camera": json.dumps(WRIST_T_CAMERA.round(9).tolist()),
    }
    return {"uvta.session": session, "uvta.calibration": calibration}


def write_robot_episode(
    path: Path, options: RobotSimOptions, metadata: dict[str, dict[str, str]]
) -> RobotEpisode:
    """Render and write one simulated robot episode to `path`."""
    t0_ns = time.time_ns()
    messages = _messages(options, t0_ns)
    counts: dict[str, int] = {}
    writer = EpisodeWriter(path)
    try:
        for name, record in metadata.items():
            writer.add_metadata(name, record)
        for log_ns, capture_ns, topic, msg in messages:
            writer.write(topic, msg, log_ns, capture_ns)
            counts[topic] = counts.get(topic, 0) + 1
        writer.add_metadata(
            "uvta.summary",
            {"duration_s": f"{options.duration_s:.3f}", "messages": str(len(messages)),
             "degraded": "false"},
        )  # fmt: skip
        writer.close()
    except BaseException:
        writer.abandon()
        raise
    full = _scene(options).full(0.0)
    return RobotEpisode(path, options.duration_s, counts, path.stat().st_size, full)


def record_robot_episodes(args: argparse.Namespace) -> int:
    """`uvta-capture --sim --robot`: write `--episodes` robot episodes (default 1)."""
    from uvta.archive.layout import episode_path

    n = args.episodes or 1
    for i in range(n):
        now = dt.datetime.now().astimezone()
        episode_id, path = episode_path(args.out, args.task, now)
        options = RobotSimOptions(seed=args.seed * 100_003 + i, duration_s=args.duration)
        metadata = session_metadata(
            options, args.task, episode_id, args.operator, now.isoformat(timespec="milliseconds")
        )
        print(f"writing robot episode {i + 1}/{n}: {path}", file=sys.stderr)
        ep = write_robot_episode(path, options, metadata)
        print(
            f"\nepisode {ep.path}  {ep.duration_s:.1f} s  {ep.file_bytes / 1e6:.1f} MB  "
            f"robot, cup {'full' if ep.full else 'empty'}"
        )
        for topic, count in sorted(ep.counts.items()):
            print(f"  {topic:<36}{count:>8}")
    return 0


__all__ = [
    "RobotEpisode",
    "RobotSimOptions",
    "record_robot_episodes",
    "session_metadata",
    "write_robot_episode",
]
