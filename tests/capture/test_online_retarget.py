"""Online retargeting: a 500 Hz exo stream in, >= 60 Hz Sharpa joints out, never blocking."""

import time

import numpy as np
import pytest
from uvta.capture.retarget import FINGERTIPS, SHARPA_JOINTS, OnlineRetargeter, messages
from uvta.drivers.base import ExoReading, Sample
from uvta.sim.scene import Scene

from uvta.hand import JOINT_LOWER, JOINT_UPPER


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
    r.close()
    assert 60 * 1.5 <= len(out) <= 100 * 1.5 + 5
    assert r.solved + r.skipped == n or r.solved + r.skipped == n - 1  # last may be pending
    assert worst_submit < 0.01  # submit never waits for a solve
    seqs = [x.source_seq for x in out]
    assert seqs == sorted(seqs)
    for x in out:
        assert (x.q >= JOINT_LOWER - 1e-6).all() and (x.q <= JOINT_UPPER + 1e-6).all()


def test_messages_carry_names_positions_and_status(ik_and_exo) -> None:
    ik, exo = ik_and_exo
    r = OnlineRetargeter(exo, ik)
    q = Scene().joints(2.0)
    r.submit(Sample("exo", 7, None, 0, ExoReading(q, np.zeros(22, np.uint16), 1)), 123)
    deadline = time.monotonic() + 10
    out = []
    while not out and time.monotonic() < deadline:
        out = r.drain()
        time.sleep(0.01)
    r.close()
    (tips_topic, tips), (joints_topic, joints) = messages(out[0], ik.joint_names)
    assert (tips_topic, joints_topic) == (FINGERTIPS, SHARPA_JOINTS)
    assert tips.frame_id == "palm" and len(tips.poses) == 5
    assert list(joints.names) == list(ik.joint_names) and len(joints.positions) == 22
    assert joints.source_seq == 7 and joints.timestamp.nanos == 123
    assert joints.iterations >= 0 and len(joints.tip_error_m) == 5
