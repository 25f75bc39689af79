"""Online retargeting: a 500 Hz exo stream in, >= 60 Hz Sharpa joints out, never blocking."""

import time

import numpy as np
import pytest

from uvta.archive.topics import FINGERTIPS, SHARPA_JOINTS
from uvta.capture.retarget import OnlineRetargeter, messages
from uvta.drivers.base import ExoReading, Sample
from uvta.hand import JOINT_LOWER, JOINT_UPPER
from uvta.ik.exo_retarget import frame_dt
from uvta.sim.scene import Scene


@pytest.fixture(scope="module")
def ik_and_exo():
    from uvta.ik import SharpaIK, load_exo

    return SharpaIK(), load_exo()


def test_keeps_the_newest_sample_and_solves_at_a_viewing_rate(ik_and_exo) -> None:
    ik, exo = ik_and_exo
    r = OnlineRetargeter(exo, ik, max_rate_hz=100)
    scene = Scene()
    t0 = time.monotonic()
    n = 0
    worst_submit = 0.0
    while time.monotonic() - t0 < 1.5:  # 500 Hz for 1.5 s
        q = scene.joints(n / 500)
        s = time.perf_counter()
        r.submit(Sample("exo", n, None, 0, ExoReading(q, np.zeros(22, np.uint16), 1)), n)
        worst_submit = max(worst_submit, time.perf_counter() - s)
        n += 1
        time.sleep(0.002)
    time.sleep(0.1)
    out = r.drain()
    assert ik.background_fallback  # a failed frame would not wait for ipopt
    r.close()
    assert not ik.background_fallback  # and its worker is gone with the stream
    assert 60 * 1.5 <= len(out) <= 100 * 1.5 + 5
    assert r.solved + r.skipped == n or r.solved + r.skipped == n - 1  # last may be pending
    assert worst_submit < 0.01  # submit never waits for a solve
    seqs = [x.source_seq for x in out]
    assert seqs == sorted(seqs)
    for x in out:
        assert (x.q >= JOINT_LOWER - 1e-6).all() and (x.q <= JOINT_UPPER + 1e-6).all()


def _first_results(r: OnlineRetargeter, timeout_s: float = 10.0) -> list:
    """What the worker has solved once it has solved something; the worker is closed."""
    deadline = time.monotonic() + timeout_s
    out: list = []
    while not out and time.monotonic() < deadline:
        out = r.drain()
        time.sleep(0.01)
    r.close()
    return out


def test_messages_carry_names_positions_and_status(ik_and_exo) -> None:
    ik, exo = ik_and_exo
    r = OnlineRetargeter(exo, ik)
    q = Scene().joints(2.0)
    r.submit(Sample("exo", 7, None, 0, ExoReading(q, np.zeros(22, np.uint16), 1)), 123)
    out = _first_results(r)
    (tips_topic, tips), (joints_topic, joints) = messages(out[0], ik.joint_names)
    assert (tips_topic, joints_topic) == (FINGERTIPS, SHARPA_JOINTS)
    assert tips.frame_id == "palm" and len(tips.poses) == 5
    assert list(joints.names) == list(ik.joint_names) and len(joints.positions) == 22
    assert joints.source_seq == 7 and joints.timestamp.nanos == 123
    assert joints.iterations >= 0 and len(joints.tip_error_m) == 5


def test_fingertip_directions_reach_the_ik_and_the_message(ik_and_exo) -> None:
    ik, exo = ik_and_exo
    r = OnlineRetargeter(exo, ik)
    q = Scene().joints(3.0)
    r.submit(Sample("exo", 8, None, 0, ExoReading(q, np.zeros(22, np.uint16), 1)), 456)
    out = _first_results(r)
    _, joints = messages(out[0], ik.joint_names)[1]
    assert len(joints.out_of_reach_m) == 5 and min(joints.out_of_reach_m) >= 0.0
    # The reported angles are those between the solution's fingertip z axes (the hand
    # model's own FK) and the exo's: nonzero, so the IK was given the directions.
    z_robot = ik.model.fk(np.array(joints.positions))[:, :3, 2]
    z_exo = exo.fingertip_poses(q)[:, :3, 2]
    angle = np.arccos(np.clip(np.sum(z_robot * z_exo, axis=-1), -1.0, 1.0))
    assert np.allclose(joints.direction_error_rad, angle, atol=1e-6)
    assert angle.max() > 1e-3
    # Position wins: the tips stay where the position-only solve puts them, within 1 mm.
    ik.reset()
    q_pos = ik.solve(exo.fingertip_poses(q)[:, :3, 3])
    tips = exo.fingertip_poses(q)[:, :3, 3]
    err_pos = np.linalg.norm(ik.model.tips(q_pos) - tips, axis=-1)
    err_pose = np.linalg.norm(ik.model.tips(np.array(joints.positions)) - tips, axis=-1)
    assert np.all(err_pose <= err_pos + 1e-3)


def test_frame_dt_between_solved_samples() -> None:
    assert frame_dt(None, 5) is None
    assert frame_dt(10, 10) == 1e-3  # stamped alike (or backwards): the smallest step
    assert frame_dt(0, 10_000_000) == pytest.approx(0.01)
    assert frame_dt(0, 5_000_000_000) == 1.0  # a long gap counts as one second
