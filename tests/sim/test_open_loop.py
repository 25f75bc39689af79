"""An open-loop replay of the nearest demonstration does worse than the closed-loop expert on
the same unseen scenes: the task needs feedback."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

from uvta.sim.evaluate import scene_seed
from uvta.sim.milestones import score_rollout
from uvta.sim.mujoco_controller import run_scripted
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import Layout
from uvta.sim.open_loop import nearest_demonstration, read_demonstration, replay
from uvta.sim.robot_episodes import RobotSimOptions, session_metadata, write_robot_episode

DEMOS, SCENES, DURATION_S = 4, 6, 6.2


def test_open_loop_replay_does_worse_than_the_expert(tmp_path: Path) -> None:
    demos = []
    for i in range(DEMOS):  # recorded and read back as any robot episode
        options = RobotSimOptions(seed=i, duration_s=DURATION_S, camera_width=64,
                                  camera_height=48)  # fmt: skip
        meta = session_metadata(options, "liquid_transfer", f"d{i}", "test", "2026-12-18T10:00")
        write_robot_episode(tmp_path / f"d{i}.mcap", options, meta)
        demos.append(read_demonstration(tmp_path / f"d{i}.mcap"))
    robot = SimRobot(render=False)
    expert = blind = 0
    for i in range(SCENES):
        layout = Layout.sample(scene_seed(0, i))
        run_scripted(robot, layout, DURATION_S)
        expert += score_rollout(robot.log).score == Fraction(1)
        replay(robot, layout, nearest_demonstration(layout, demos))
        blind += score_rollout(robot.log).score == Fraction(1)
    assert expert >= SCENES - 1
    assert blind <= SCENES // 2 < expert
