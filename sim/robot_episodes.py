"""Simulated robot episodes: the Wave hand in MuJoCo, written on the robot episode contract.

`uvta-capture --task T --sim --robot` writes demonstrations of the scripted demonstrator
(uvta.sim.mujoco_controller) in randomised scenes (cup position, fill and the wrist's start
from the seed), its executed commands perturbed to show recoveries (uvta.sim.command_noise);
`uvta-eval` writes its closed-loop rollouts the same way. Every control period (30 Hz)
gives one wrist image (the fisheye renderer drawing the simulated poses), the five fingertip
deformation maps of the MuJoCo contacts, the commanded and measured wrist and hand.

There is no robot wire protocol to emulate here (a lab converts its own teleop logs into
this contract), so episodes are written as fast as they simulate, not in real time;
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
from uvta.sim.mujoco_robot import RolloutLog, SimRobot
from uvta.sim.mujoco_task import CONTROL_HZ, Layout
from uvta.sim.scene import WRIST_T_CAMERA
from uvta.sim.wave_tactile import MAP_HEIGHT, MAP_WIDTH

_NS = 1_000_000_000


@dataclass(frozen=True)
class RobotSimOptions:
    """One simulated robot episode: its scene seed, length and camera size."""

    seed: int = 0  # picks the cup's position and whether it is full (Layout.sample)
    duration_s: float = 8.0  # one scripted demonstration takes 8 s
    camera_width: int = 640
    camera_height: int = 480
    rate_hz: int = CONTROL_HZ  # camera, touch and control are all logged per control period
    # Demonstrations only: the executed wrist is pushed off the demonstrator's command in a
    # few smooth bumps while its command is logged (uvta.sim.command_noise, DART).
    command_noise: bool = True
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
    milestones: tuple[str, ...] = ()  # what the demonstrator achieved (uvta.sim.milestones)


def _pose_msg(frame: str, m: np.ndarray, ns: int) -> Any:
    msg = PoseInFrame(frame_id=frame)
    set_time(msg.timestamp, ns)
    fill_pose(msg.pose, m[:3, 3], matrix_quat(m))
    return msg


def _joints_msg(q: np.ndarray, ns: int, seq: int, method: str) -> Any:
    msg = SharpaJoints(
        source_seq=seq, names=list(JOINT_NAMES), positions=[float(v) for v in q], success=True
    )
    msg.method = method
    set_time(msg.timestamp, ns)
    return msg


def log_messages(
    log: RolloutLog, options: RobotSimOptions, t0_ns: int, method: str = "teleop"
) -> list[tuple[int, int, str, Any]]:
    """Every message of one logged rollout as (log ns, capture ns, topic, message)."""
    lat = options.latency_ns
    out: list[tuple[int, int, str, Any]] = []
    cam_q = matrix_quat(WRIST_T_CAMERA)
    for k, s in enumerate(log.steps):
        ns = t0_ns + round(s.t * _NS)

        def add(kind: str, topic: str, msg: Any, ns: int = ns) -> None:
            out.append((ns + lat[kind], ns, topic, msg))

        if s.jpeg is not None:
            img = CompressedImage(frame_id=CAMERA, data=s.jpeg)
            img.format = "jpeg"
            set_time(img.timestamp, ns)
            add("camera", CAMERA_IMAGE, img)
        for finger in FINGERS:
            raw = RawImage(frame_id=f"{finger}_tip", width=MAP_WIDTH, height=MAP_HEIGHT)
            raw.encoding, raw.step, raw.data = "mono8", MAP_WIDTH, s.maps[finger].tobytes()
            set_time(raw.timestamp, ns)
            add("tactile", robot_deformation_topic(finger), raw)
        add("control", ROBOT_EE_COMMAND, _pose_msg(WORLD, s.wrist_command, ns))
        add("control", ROBOT_EE_POSE, _pose_msg(WORLD, s.wrist, ns))
        add("control", ROBOT_HAND_COMMAND, _joints_msg(s.joint_command, ns, k, method))
        add("control", ROBOT_HAND_STATE, _joints_msg(s.joints, ns, k, "measured"))
        tfs = FrameTransforms()
        fill_transform(tfs.transforms.add(), WORLD, WRIST, s.wrist, ns)
        fill_transform(tfs.transforms.add(), WRIST, CAMERA, WRIST_T_CAMERA, ns, cam_q)
        add("control", TF, tfs)
    out.sort(key=lambda m: (m[0], m[1]))
    return out


def session_metadata(
    options: RobotSimOptions, task: str, episode_id: str, operator: str, started: str
) -> dict[str, dict[str, str]]:
    """The `uvta.session`, `uvta.calibration` and `uvta.scene` records of a simulated robot
    episode."""
    from uvta.version import software_version

    rig = {"source": "simulated robot (MuJoCo: Sharpa Wave hand on a floating wrist)",
           **asdict(options)}  # fmt: skip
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
    layout = Layout.sample(options.seed)
    scene = {"cup_xy": json.dumps(layout.cup_xy.round(6).tolist()),
             "bowl_xy": json.dumps(layout.bowl_xy.round(6).tolist()),
             "full": str(layout.full).lower(),
             "wrist_start_offset": json.dumps(layout.start_offset.round(6).tolist()),
             "wrist_start_yaw": f"{layout.start_yaw:.6f}"}  # fmt: skip
    return {"uvta.session": session, "uvta.calibration": calibration, "uvta.scene": scene}


def write_log(
    path: Path,
    log: RolloutLog,
    options: RobotSimOptions,
    metadata: dict[str, dict[str, str]],
    method: str = "teleop",
) -> dict[str, int]:
    """Write one logged rollout as a robot episode at `path`; message counts per topic."""
    messages = log_messages(log, options, time.time_ns(), method)
    counts: dict[str, int] = {}
    writer = EpisodeWriter(path)
    try:
        for name, record in metadata.items():
            writer.add_metadata(name, record)
        for log_ns, capture_ns, topic, msg in messages:
            writer.write(topic, msg, log_ns, capture_ns)
            counts[topic] = counts.get(topic, 0) + 1
        duration = log.steps[-1].t if log.steps else 0.0
        writer.add_metadata(
            "uvta.summary",
            {"duration_s": f"{duration:.3f}", "messages": str(len(messages)),
             "degraded": "false"},
        )  # fmt: skip
        writer.close()
    except BaseException:
        writer.abandon()
        raise
    return counts


def write_robot_episode(
    path: Path, options: RobotSimOptions, metadata: dict[str, dict[str, str]]
) -> RobotEpisode:
    """Simulate one scripted demonstration in the scene of options.seed and write it."""
    from uvta.sim.command_noise import CommandNoise
    from uvta.sim.milestones import score_rollout
    from uvta.sim.mujoco_controller import run_scripted

    robot = SimRobot(options.camera_width, options.camera_height, render=True,
                     seed=options.seed)  # fmt: skip
    layout = Layout.sample(options.seed)
    noise = CommandNoise() if options.command_noise else None
    run_scripted(robot, layout, options.duration_s, noise, noise_seed=options.seed)
    score = score_rollout(robot.log)
    record = {"milestones": ";".join(score.achieved), "score": str(float(score.score))}
    counts = write_log(path, robot.log, options, {**metadata, "uvta.demonstration": record})
    return RobotEpisode(path, options.duration_s, counts, path.stat().st_size, layout.full,
                        score.achieved)  # fmt: skip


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
            f"robot, cup {'full' if ep.full else 'empty'}, demonstrator reached "
            f"{ep.milestones[-1] if ep.milestones else 'no milestone'}"
        )
        for topic, count in sorted(ep.counts.items()):
            print(f"  {topic:<36}{count:>8}")
    return 0


__all__ = [
    "RobotEpisode",
    "RobotSimOptions",
    "log_messages",
    "record_robot_episodes",
    "session_metadata",
    "write_log",
    "write_robot_episode",
]
