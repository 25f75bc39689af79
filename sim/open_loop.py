"""Open-loop replay: a recorded demonstration's commands played blind in another scene.

The floor of the ladder (tools/bench/ladder.py). The replay knows where its own wrist starts
(it plays the demonstration's wrist path relative to the demonstration's start, from the new
start) but not where the cup stands: what it achieves is what the task gives without
looking. A task where this scores well does not need perception.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uvta.archive.reader import open_episode
from uvta.sim.mujoco_controller import start_episode, start_pose
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import Layout
from uvta.training.streams import read_streams


@dataclass(frozen=True)
class Demonstration:
    """A recorded robot demonstration's scene and its commands at the control rate."""

    layout: Layout
    wrist_commands: np.ndarray  # (N, 4, 4) world
    joint_commands: np.ndarray  # (N, 22)


def read_demonstration(path: Path) -> Demonstration:
    """A simulated robot episode's scene (from its recorded seed) and its commands."""
    rig = json.loads(open_episode(path).session.get("rig", "{}"))
    if "seed" not in rig:
        raise ValueError(f"{path}: not a simulated robot episode (its rig has no scene seed)")
    s = read_streams(path)
    assert s.wrist_command is not None and s.joints_command is not None  # robot episodes
    return Demonstration(Layout.sample(int(rig["seed"])), s.wrist_command.values,
                         s.joints_command.values)  # fmt: skip


def start_distance(a: Layout, b: Layout) -> float:
    """How far apart two scenes' wrist starts are (m, counting 0.1 m per radian of yaw)."""
    offset = float(np.linalg.norm(a.start_offset - b.start_offset))
    return offset + 0.1 * abs(a.start_yaw - b.start_yaw)


def nearest_demonstration(layout: Layout, demos: list[Demonstration]) -> Demonstration:
    """The demonstration whose wrist started nearest to where `layout`'s wrist starts."""
    if not demos:
        raise ValueError("no demonstrations to replay")
    return min(demos, key=lambda d: start_distance(layout, d.layout))


def replay(robot: SimRobot, layout: Layout, demo: Demonstration) -> None:
    """Reset `robot` to `layout` and play `demo`'s commands from this scene's start."""
    moved = start_pose(layout) @ np.linalg.inv(start_pose(demo.layout))  # demo -> this start
    start_episode(robot, layout)
    for wrist, q in zip(demo.wrist_commands, demo.joint_commands, strict=True):
        robot.step(moved @ wrist, q)


__all__ = ["Demonstration", "nearest_demonstration", "read_demonstration", "replay",
           "start_distance"]  # fmt: skip
