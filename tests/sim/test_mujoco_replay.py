"""A demonstration's training actions, replayed through the deployment's anchoring in the
simulator, redo the demonstration: what a perfectly learned policy would output succeeds."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import pytest

from uvta.sim.milestones import score_rollout
from uvta.sim.mujoco_controller import start_episode
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import Layout
from uvta.sim.robot_episodes import RobotSimOptions, session_metadata, write_robot_episode
from uvta.training.frames import FrameConfig, episode_frames
from uvta.training.rotation import anchor_targets
from uvta.training.streams import read_streams

EXECUTE = 8  # waypoints executed per plan, as deployed


@pytest.mark.parametrize("seed", [0, 1])  # scene 0 holds water, scene 1 does not
def test_replayed_training_actions_succeed(seed: int, tmp_path: Path) -> None:
    # Unperturbed: with the demonstrations' DART noise the actions correct a push that a
    # replay from the unpushed wrist never had.
    options = RobotSimOptions(seed=seed, duration_s=7.0, camera_width=160, camera_height=120,
                              command_noise=False)  # fmt: skip
    path = tmp_path / "demo.mcap"
    meta = session_metadata(options, "liquid_transfer", "demo", "test", "2026-12-17T10:00:00")
    demo = write_robot_episode(path, options, meta)
    assert demo.full == (seed == 0) and demo.milestones[-1] == "dispense"
    span = episode_frames(read_streams(path), FrameConfig()).spans[0]
    layout = Layout.sample(seed)
    robot = SimRobot(render=False)
    start_episode(robot, layout)
    for k in range(0, len(span.times_ns), EXECUTE):
        chunk = span.action[k].astype(float)  # what training asks the policy to output here
        targets = anchor_targets(robot.last.wrist, chunk[:EXECUTE, :9])
        robot.execute(targets, chunk[:EXECUTE, 9:])
    assert score_rollout(robot.log).score == Fraction(1)
