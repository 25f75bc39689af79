"""The scripted demonstration: deterministic, within limits, and consistent across streams."""

import numpy as np

from uvta.drivers.fsr_codec import ADC_MAX
from uvta.hand import JOINT_LOWER, JOINT_NAMES, JOINT_UPPER
from uvta.sim.scene import (
    LIGHTHOUSE_T_REFERENCE,
    WRIST_T_CAMERA,
    WRIST_T_TRACKER,
    Scene,
    SceneConfig,
    finger_points,
    matrix_pose,
    pose_matrix,
)

TIMES = np.linspace(0.0, 16.0, 641)


def test_same_seed_same_demonstration_other_seed_differs() -> None:
    a, b, c = Scene(SceneConfig(seed=4)), Scene(SceneConfig(seed=4)), Scene(SceneConfig(seed=5))
    for t in (0.3, 2.1, 4.4):
        assert np.array_equal(a.joints(t), b.joints(t))
        assert np.array_equal(a.fsr_counts(t), b.fsr_counts(t))
        assert np.array_equal(a.wrist_pose(t), b.wrist_pose(t))
    assert not np.array_equal(a.wrist_pose(2.1), c.wrist_pose(2.1))


def test_joints_stay_within_the_sharpa_limits() -> None:
    s = Scene()
    q = np.array([s.joints(t) for t in TIMES])
    assert q.shape == (len(TIMES), len(JOINT_NAMES)) == (641, 22)
    assert (q >= JOINT_LOWER).all() and (q <= JOINT_UPPER).all()


def test_motion_is_smooth() -> None:
    s = Scene()
    dt = TIMES[1] - TIMES[0]
    pos = np.array([s.wrist_pose(t)[:3, 3] for t in TIMES])
    q = np.array([s.joints(t) for t in TIMES])
    assert np.abs(np.diff(pos, axis=0)).max() / dt < 1.5  # m/s, a human reach
    assert np.abs(np.diff(q, axis=0)).max() / dt < 15.0  # rad/s


def test_pressure_only_while_the_hand_is_closed_on_the_cup() -> None:
    s = Scene()
    for t in TIMES:
        counts = s.fsr_counts(t)
        assert counts.dtype == np.uint16 and counts.shape == (20,)
        assert counts.max() <= ADC_MAX
        touching = s.contact_force(t).sum() > 0
        if s.closure(t) < 0.3:
            assert not touching
        if s.carrying(t):
            assert touching and counts[:4].max() > 500  # thumb presses while carrying


def test_cup_moves_with_the_wrist_while_carried() -> None:
    s = Scene()
    carried = [t for t in TIMES[TIMES < 8.0] if s.carrying(t)]  # the first cycle's carry
    assert carried
    t0, t1 = carried[0], carried[len(carried) // 2]
    rel0 = np.linalg.inv(s.wrist_pose(t0)) @ s.cup_pose(t0)
    rel1 = np.linalg.inv(s.wrist_pose(t1)) @ s.cup_pose(t1)
    assert np.allclose(rel0, rel1, atol=1e-9)
    assert s.cup_pose(t1)[2, 3] > 0.05  # lifted off the table


def test_tracker_poses_compose_to_the_wrist_pose() -> None:
    s = Scene()
    t = 3.3
    ref = s.tracker_pose("reference", t)
    wrist = s.tracker_pose("wrist", t)
    assert np.allclose(ref, LIGHTHOUSE_T_REFERENCE)
    assert np.allclose(np.linalg.inv(ref) @ wrist, s.wrist_pose(t) @ WRIST_T_TRACKER)


def test_fixed_transforms_are_rigid() -> None:
    for t in (WRIST_T_CAMERA, WRIST_T_TRACKER, LIGHTHOUSE_T_REFERENCE):
        r = t[:3, :3]
        assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)


def test_pose_round_trip() -> None:
    t = Scene().wrist_pose(5.0)
    p, q = matrix_pose(t)
    assert np.allclose(pose_matrix(p, q), t)


def test_finger_points_curl_towards_the_palm() -> None:
    open_tips = finger_points(np.zeros(22))[:, -1]
    fist = finger_points(JOINT_UPPER * 0.4)[:, -1]
    assert (fist[1:, 2] > open_tips[1:, 2] + 0.03).all()  # fingertips move to +z (palm side)


def test_touch_tells_a_full_cup_from_an_empty_one_before_vision_can() -> None:
    from uvta.sim.fisheye_render import FisheyeRenderer

    full = Scene(SceneConfig(seed=2, full=True))
    empty = Scene(SceneConfig(seed=2, full=False))
    weigh = 0.38 * full.config.cycle_s  # lifted and held still, before the paths diverge
    a, b = FisheyeRenderer(full).render(weigh), FisheyeRenderer(empty).render(weigh)
    assert np.array_equal(a, b)  # the wrist camera sees the same thing
    assert np.allclose(full.joints(weigh), empty.joints(weigh))
    felt = full.contact_force(weigh).sum() - empty.contact_force(weigh).sum()
    assert felt > 5 * (2.5 - 0.3) * 0.9  # every touching finger holds the water's weight
    later = 0.6 * full.config.cycle_s
    moved = np.linalg.norm(full.wrist_pose(later)[:3, 3] - empty.wrist_pose(later)[:3, 3])
    assert moved > 0.1  # full: carried to the container; empty: put back


def test_human_cycles_vary_the_scene_and_robot_ones_do_not() -> None:
    human = Scene(SceneConfig(seed=5))
    robot = Scene(SceneConfig(seed=5, fixed_layout=True))
    cyc = [human.cycle(k * 8.0) for k in range(12)]
    assert len({c.cup_home.tobytes() for c in cyc}) == 12
    assert len({c.cup_bgr for c in cyc}) > 1 and len({c.table_bgr for c in cyc}) > 1
    assert {c.full for c in cyc} == {True, False}
    rob = [robot.cycle(k * 8.0) for k in range(12)]
    assert len({c.cup_home.tobytes() for c in rob}) == 1 and len({c.cup_bgr for c in rob}) == 1
    assert {c.full for c in rob} == {True, False}
    assert robot.glove == "robot" and np.allclose(
        robot.wrist_pose(0.0), robot.wrist_pose(8.0), atol=0.02
    )


def test_times_before_the_scene_clock_starts_are_valid() -> None:
    s = Scene(SceneConfig(seed=3))
    assert s.fsr_counts(-0.4).shape == (20,) and s.wrist_pose(-8.5).shape == (4, 4)
