"""The scripted demonstrator succeeds in randomised scenes, deciding the fill by touch alone."""

from __future__ import annotations

from fractions import Fraction

from uvta.sim.milestones import score_rollout
from uvta.sim.mujoco_controller import run_scripted
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import Layout

SCENES = 10
DURATION_S = 6.2  # both endings are complete by then (pour at 5.7 s, let go by 5.8 s)


def test_scripted_controller_succeeds_in_randomised_scenes() -> None:
    robot = SimRobot(render=False)
    layouts = [Layout.sample(1000 + i) for i in range(SCENES)]
    assert 0 < sum(lay.full for lay in layouts) < SCENES  # both fills are tried
    assert len({tuple(lay.cup_xy.round(4)) for lay in layouts}) == SCENES
    wins = 0
    for lay in layouts:
        ctl = run_scripted(robot, lay, DURATION_S)
        assert ctl.decision is not None and ctl.decision.full == lay.full
        wins += score_rollout(robot.log).score == Fraction(1)
    assert wins >= 0.9 * SCENES
