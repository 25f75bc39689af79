"""The scripted demonstrator succeeds in randomised scenes, deciding the fill by touch alone,
whether or not its executed commands are perturbed (the demonstrations' DART noise)."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
from scipy.spatial.transform import Rotation

from uvta.sim.command_noise import CommandNoise, NoiseInjector
from uvta.sim.milestones import score_rollout
from uvta.sim.mujoco_controller import (
    Phase,
    ScriptedController,
    run_scripted,
    start_episode,
    start_pose,
)
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import Layout

SCENES = 8
DURATION_S = 6.2  # both endings are complete by then (poured by about 5 s, let go by about 4.6 s)


def test_scenes_draw_the_wrist_start_apart_from_the_cup() -> None:
    layouts = [Layout.sample(s) for s in range(200)]
    cup = np.array([lay.cup_xy for lay in layouts])
    start = np.array([lay.start_offset[:2] for lay in layouts])
    yaw = np.array([lay.start_yaw for lay in layouts])
    assert np.ptp(start, axis=0).min() > 0.08 and np.ptp(yaw) > np.radians(30)
    for axis in range(2):  # independent draws: no correlation to speak of
        assert abs(np.corrcoef(cup[:, axis], start[:, axis])[0, 1]) < 0.2


def test_scripted_controller_succeeds_in_randomised_scenes() -> None:
    robot = SimRobot(render=False)
    layouts = [Layout.sample(1000 + i) for i in range(SCENES)]
    assert 0 < sum(lay.full for lay in layouts) < SCENES  # both fills are tried
    wins = 0
    for lay in layouts:
        ctl = run_scripted(robot, lay, DURATION_S)
        assert not robot.log.steps[0].hand_on_cup  # no start touches the cup
        assert ctl.decision is not None and ctl.decision.full == lay.full
        score = score_rollout(robot.log)
        assert score.decided_right  # the scorer sees the branch the touch decided
        wins += score.score == Fraction(1)
    assert wins >= SCENES - 1


def test_perturbed_demonstrations_recover_and_still_succeed() -> None:
    robot = SimRobot(render=False)
    wins, pushed = 0, []
    for i in range(SCENES):
        lay = Layout.sample(2000 + i)
        run_scripted(robot, lay, DURATION_S)
        calm = np.array([s.wrist[:3, 3] for s in robot.log.steps])
        run_scripted(robot, lay, DURATION_S, CommandNoise(), noise_seed=2000 + i)
        steps = robot.log.steps
        # The executed pose was pushed: the wrist's path leaves the unperturbed one's by
        # centimetres, and the demonstrator, commanding from the measured pose, still
        # finishes the task from wherever it was pushed.
        path = np.array([s.wrist[:3, 3] for s in steps])
        pushed.append(float(np.linalg.norm(path - calm, axis=1).max()))
        wins += score_rollout(robot.log).score == Fraction(1)
    assert np.median(pushed) > 0.008
    assert wins >= SCENES - 1


def test_each_command_is_computed_from_the_measured_pose() -> None:
    # DART's premise: the action logged for a perturbed state is the demonstrator's own for
    # that state. Push the executed wrist by hand for a while; the logged commands follow it
    # (each within one step of the measured pose), and the reach still arrives.
    robot = SimRobot(render=False)
    lay = Layout.sample(7)
    start_episode(robot, lay)
    ctl = ScriptedController(robot)
    shove = np.eye(4)
    shove[:3, 3] = [0.0, 0.004, 0.0]  # 4 mm sideways per period for 10 periods
    for k in range(60):
        wrist, q = ctl.command()
        robot.step(wrist, q, shove @ wrist if 5 <= k < 15 else None)
    steps = robot.log.steps
    lead = [np.linalg.norm(s.wrist_command[:3, 3] - s.wrist[:3, 3]) for s in steps[:-1]]
    assert max(lead) <= 0.5 / 30 + 1e-6  # never more than one period at the reach's speed
    assert ctl.phase is not Phase.REACH  # it got to the pre-grasp all the same


def test_the_put_back_is_told_from_the_grasp_and_the_lift() -> None:
    # A policy sees little of the past: "gripping the cup on the table, about to lift" and
    # "... about to let go" must not be one state. The empty cup goes back turned about its
    # axis, so every pose of the let-go is well away (in turn) from every pose of the grasp,
    # and the hand then rests above every start the scenes draw; and it goes down in a
    # lighter grip, so near the table the pads tell the way down from the way up.
    robot = SimRobot(render=False)
    lay = next(Layout.sample(s) for s in range(3000, 3100) if not Layout.sample(s).full)
    start_episode(robot, lay)
    ctl = ScriptedController(robot)
    poses: dict[Phase, list[np.ndarray]] = {}
    near_table: dict[Phase, list[float]] = {Phase.LIFT: [], Phase.LOWER: []}
    for _ in range(round(7.5 * 30)):
        wrist, q = ctl.command()
        poses.setdefault(ctl.phase, []).append(robot.last.wrist.copy())
        robot.step(wrist, q)
        if ctl.phase in near_table and 0.002 < robot.sim.cup_pose()[2, 3] < 0.03:
            near_table[ctl.phase].append(float(robot.last.token.sum()))
    assert ctl.phase is Phase.AWAY and score_rollout(robot.log).score == Fraction(1)
    assert near_table[Phase.LIFT] and near_table[Phase.LOWER]
    assert max(near_table[Phase.LOWER]) < 0.6 * min(near_table[Phase.LIFT])
    grasp = poses[Phase.APPROACH] + poses[Phase.CLOSE]
    for pose in poses[Phase.RELEASE]:
        turn = [Rotation.from_matrix(pose[:3, :3] @ g[:3, :3].T).magnitude() for g in grasp]
        assert min(turn) > np.radians(20)
    starts = [start_pose(Layout.sample(s))[2, 3] for s in range(200)]
    rest = poses[Phase.AWAY][-1]
    assert rest[2, 3] > max(starts) + 0.02


def test_pushes_near_the_cup_are_millimetres_and_the_weighing_is_never_pushed() -> None:
    # The failures a learned policy shows are at the cup (an approach a centimetre long, a
    # wrist that sinks while the fingers close): the demonstrations are pushed there too, a
    # few millimetres, and never while the cup is weighed, tipped or set down.
    robot = SimRobot(render=False)
    near: list[float] = []
    for i in range(4):
        lay = Layout.sample(4000 + i)
        start_episode(robot, lay)
        ctl = ScriptedController(robot)
        injector = NoiseInjector(CommandNoise(), 4000 + i)
        for _ in range(240):
            wrist, q = ctl.command()
            executed = injector.nudge(wrist, ctl.phase.value, ctl.phase_k / 30.0, 1.0 / 30.0)
            push = float(np.linalg.norm(executed[:3, 3] - wrist[:3, 3]))
            if ctl.phase in (Phase.APPROACH, Phase.CLOSE):
                near.append(push)
            if ctl.phase in (Phase.WEIGH, Phase.TILT, Phase.POUR, Phase.LOWER, Phase.RELEASE):
                assert push == 0.0
            robot.step(wrist, q, executed)
        assert score_rollout(robot.log).score == Fraction(1)
    assert 0.0002 < max(near) < 0.005  # per period; a bump there is 11 mm at most in all


def test_the_lift_is_mostly_done_within_one_executed_chunk() -> None:
    # A policy cannot see how high it has lifted the cup (it stays where it was in the wrist
    # camera's view): one that replans half-way up holds there. So the demonstrator's lift
    # covers most of its height within the 8 periods a policy executes of one chunk.
    robot = SimRobot(render=False)
    full = next(Layout.sample(s) for s in range(3000, 3100) if Layout.sample(s).full)
    empty = next(Layout.sample(s) for s in range(3000, 3100) if not Layout.sample(s).full)
    for lay in (full, empty):
        start_episode(robot, lay)
        ctl = ScriptedController(robot)
        heights: list[float] = []
        while len(heights) < 9:
            wrist, q = ctl.command()
            robot.step(wrist, q)
            if ctl.phase is Phase.LIFT or heights:
                heights.append(float(robot.last.wrist[2, 3]))
        assert heights[8] - heights[0] > 0.75 * (ctl.lifted[2, 3] - ctl.grasp[2, 3])
