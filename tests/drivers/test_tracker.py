"""VIVE tracker sources: synthetic, supervised child over a real pipe, replay, libsurvive."""

from __future__ import annotations

import importlib.util
import os
import signal
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uvta.drivers.base import DeviceError, Sample
from uvta.drivers.survive_child import ChildTrackerSource, SurviveTrackerSource
from uvta.drivers.tracker import TrackerConfig, open_tracker_source
from uvta.drivers.tracker_replay import PoseFileWriter, ReplayTrackerSource, read_pose_file
from uvta.sim.scene import WRIST_T_TRACKER, Scene, pose_matrix
from uvta.sim.tracker_emulator import (
    DEFAULT_SERIALS,
    SyntheticChildTrackerSource,
    SyntheticTrackerSource,
)

REF, WRIST = DEFAULT_SERIALS["reference"], DEFAULT_SERIALS["wrist"]
ROLES = {REF: "reference", WRIST: "wrist"}


def wait_for(cond, timeout: float = 15.0, what: str = "condition") -> float:
    """Poll `cond` until true; seconds it took."""
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)
    return time.monotonic() - t0


def by_stream(samples: list[Sample]) -> dict[str, list[Sample]]:
    out: dict[str, list[Sample]] = defaultdict(list)
    for s in samples:
        out[s.stream].append(s)
    return out


def config(timeout_s: float = 0.25, **kw) -> TrackerConfig:
    return TrackerConfig(dict(ROLES), backend="emulated", tracking_loss_timeout_s=timeout_s, **kw)


@pytest.mark.parametrize(
    ("roles", "needle"),
    [
        ({REF: "reference"}, "no tracker serial has role 'wrist'"),
        ({REF: "wrist", WRIST: "wrist"}, "role 'wrist' is given to two serials"),
        ({REF: "reference", WRIST: "elbow"}, "unknown role 'elbow'"),
    ],
)
def test_config_roles_checked(roles, needle):
    with pytest.raises(DeviceError) as err:
        TrackerConfig(roles)
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_synthetic_delivers_both_roles_at_rate_as_sent():
    got: list[Sample] = []
    src = SyntheticTrackerSource(Scene(), rate_hz=250.0, config=config())
    t0 = time.monotonic()
    src.start(got.append)
    wait_for(lambda: len(got) >= 2 * 250, what="1 s of poses")
    health = src.health()
    src.stop()
    elapsed = time.monotonic() - t0
    streams = by_stream(got)
    assert set(streams) == {"tracker/reference", "tracker/wrist"}
    for role in ("reference", "wrist"):
        n = len(streams[f"tracker/{role}"])
        assert 0.9 * 250 * elapsed - 5 <= n <= 250 * elapsed + 5
        assert health.extra[f"{role}_rate_hz"] == pytest.approx(250.0, rel=0.15)
        assert [s.seq for s in streams[f"tracker/{role}"]] == list(range(n))
    assert health.state == "running" and health.message == ""
    assert len(got) == len(src.sent)
    for s, sent in zip(got, src.sent, strict=True):
        assert s.stream == f"tracker/{sent.role}" and s.seq == sent.seq
        assert s.device_time_ns == sent.true_time_ns
        assert s.payload.serial == sent.serial and s.payload.tracking
        assert np.array_equal(s.payload.position, sent.position)
        assert np.array_equal(s.payload.quaternion, sent.quaternion)
    arrivals = [s.host_arrival_ns for s in got]
    assert arrivals == sorted(arrivals)


def test_relative_pose_is_scene_wrist_within_noise():
    got: list[Sample] = []
    scene = Scene()
    src = SyntheticTrackerSource(scene, rate_hz=250.0, config=config())
    src.start(got.append)
    wait_for(lambda: len(got) >= 200, what="poses")
    src.stop()
    pairs: dict[int, dict[str, Sample]] = defaultdict(dict)
    for s in got:
        pairs[s.device_time_ns][s.payload.role] = s
    dp, dr = [], []
    for t_ns, pair in pairs.items():
        if len(pair) < 2:
            continue
        ref, wr = (
            pose_matrix(pair[r].payload.position, pair[r].payload.quaternion)
            for r in ("reference", "wrist")
        )
        rel = np.linalg.inv(ref) @ wr
        truth = scene.wrist_pose(t_ns / 1e9) @ WRIST_T_TRACKER
        dp.append(np.linalg.norm(rel[:3, 3] - truth[:3, 3]))
        dr.append(Rotation.from_matrix(truth[:3, :3].T @ rel[:3, :3]).magnitude())
    assert len(dp) >= 90
    assert max(dp) < 1e-3 and np.degrees(max(dr)) < 0.1  # sub-mm, sub-0.1 degree
    assert np.mean(dp) > 1e-5  # the noise is really there


@pytest.mark.parametrize("mode", ["silent", "flag"])
def test_tracking_loss_detected_named_counted(mode):
    got: list[Sample] = []
    rate, loss_s = 250.0, 1.0
    src = SyntheticTrackerSource(Scene(), rate_hz=rate, config=config(timeout_s=0.2))
    src.start(got.append)
    wait_for(lambda: len(got) >= 100, what="poses")
    src.lose_tracking("wrist", loss_s, mode)
    wait_for(lambda: src.health().state == "degraded", what="degraded")
    h = src.health()
    assert "wrist" in h.message and WRIST in h.message and "reference" not in h.message
    assert h.extra["wrist_tracking"] == 0 and h.extra["reference_tracking"] == 1
    wait_for(lambda: src.health().state == "running", timeout=10.0, what="recovery")
    tail = len(got)
    wait_for(lambda: len(got) >= tail + 50, what="poses after the loss")
    h = src.health()
    src.stop()
    assert h.extra["wrist_loss_events"] == 1 and h.extra["reference_loss_events"] == 0
    assert 0.9 * loss_s <= h.extra["wrist_lost_s"] <= loss_s + 0.5  # host-time measured
    wrist = by_stream(got)["tracker/wrist"]
    good = np.array([s.device_time_ns for s in wrist if s.payload.tracking])
    period = 1e9 / rate
    gap = np.diff(good).max()
    assert loss_s * 1e9 <= gap <= loss_s * 1e9 + 2 * period  # bounded by the loss window
    untracked = [s for s in wrist if not s.payload.tracking]
    if mode == "silent":
        assert not untracked
        assert np.diff([s.device_time_ns for s in wrist]).max() == gap
    else:
        assert len(untracked) == round(loss_s * rate)  # every tick in the window, flagged
    ref_t = [s.device_time_ns for s in by_stream(got)["tracker/reference"]]
    assert np.diff(ref_t).max() <= period + 1


def test_unknown_serial_counted_not_delivered():
    got: list[Sample] = []
    cfg = TrackerConfig({REF: "reference", "LHR-0THER": "wrist"}, tracking_loss_timeout_s=0.1)
    src = SyntheticTrackerSource(Scene(), serials=dict(DEFAULT_SERIALS), config=cfg)
    src.start(got.append)
    wait_for(lambda: src.health().state == "degraded", what="wrist lost")
    h = src.health()
    assert "LHR-0THER" in h.message and f"unknown tracker serial(s) {WRIST}" in h.message
    src.stop()
    h = src.health()
    assert {s.stream for s in got} == {"tracker/reference"}
    assert h.extra["unknown_serials"] == WRIST
    assert h.extra["unknown_poses"] == sum(1 for p in src.sent if p.serial == WRIST)
    assert h.extra["wrist_loss_events"] == 1


def test_child_crash_detected_and_restarted(tmp_path: Path):
    got: list[Sample] = []
    log_path = tmp_path / "child_sent.csv"
    src = SyntheticChildTrackerSource(config=config(timeout_s=5.0), log_path=log_path)
    beats: list[float] = []
    done = threading.Event()

    def heartbeat() -> None:  # another thread of the parent: it must not notice the crash
        while not done.is_set():
            beats.append(time.monotonic())
            time.sleep(0.01)

    hb = threading.Thread(target=heartbeat, daemon=True)
    hb.start()
    src.start(got.append)
    try:
        assert src.health().extra["child_clock"] == "synthetic"
        wait_for(lambda: len(got) >= 100, what="poses over the pipe")
        for n, (how, expect) in enumerate([("SIGSEGV", "SIGSEGV"), ("abort", "SIGABRT")], 1):
            pid = src.child_pid
            assert src.crash_child(how)  # the child signals itself, as a libsurvive fault would
            took = wait_for(lambda n=n: src.health().extra["child_exits"] == n, what="death")
            h = src.health()
            assert took < 2.0
            assert h.state == "reconnecting" and expect in h.message
            assert h.extra["child_last_exit"] == expect
            before = len(got)
            wait_for(lambda b=before: len(got) >= b + 50, timeout=30.0, what="poses resume")
            assert src.child_pid not in (None, pid)
            assert src.health().state == "running"
        h = src.health()
        assert h.extra["child_starts"] == 3 and h.reconnects == 2
    finally:
        src.stop()
        done.set()
        hb.join()
    assert hb.is_alive() is False and max(np.diff(beats)) < 1.0
    assert src.child_pid is None
    # everything the child logged as sent arrived, in order and bit-exact
    sent = read_pose_file(log_path)
    streams = by_stream(got)
    for serial, role in ROLES.items():
        mine = [i for i, s in enumerate(sent.serial) if s == serial]
        recv = streams[f"tracker/{role}"]
        assert len(recv) == len(mine)
        assert [s.seq for s in recv] == list(range(len(recv)))
        assert np.array_equal([s.payload.position for s in recv], sent.position[mine])
        assert np.array_equal([s.payload.quaternion for s in recv], sent.quaternion[mine])
        dev = np.array([s.device_time_ns for s in recv])
        assert (np.diff(dev) > 0).all()  # the restarted child's clock is carried on


def test_child_loses_tracking_and_is_killed_from_outside():
    got: list[Sample] = []
    src = SyntheticChildTrackerSource(config=config(timeout_s=0.2), backoff_s=(0.05, 1.0))
    src.start(got.append)
    try:
        wait_for(lambda: len(got) >= 20, what="poses")
        assert src.lose_tracking("wrist", 0.5, "flag")
        wait_for(lambda: src.health().state == "degraded", what="wrist lost over the pipe")
        wait_for(lambda: src.health().state == "running", what="wrist back")
        h = src.health()
        assert h.extra["wrist_loss_events"] == 1 and h.extra["reference_loss_events"] == 0
        flagged = [s for s in got if not s.payload.tracking]
        assert len(flagged) == 125 and {s.payload.role for s in flagged} == {"wrist"}
        pid = src.child_pid
        os.kill(pid, signal.SIGKILL)  # as the OOM killer would
        wait_for(lambda: src.health().extra["child_exits"] == 1, what="death")
        assert "SIGKILL" in src.health().message
        before = len(got)
        wait_for(lambda: len(got) >= before + 20, timeout=30.0, what="poses resume")
        assert src.child_pid not in (None, pid)
    finally:
        src.stop()
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # reaped, not a zombie


def test_missing_pysurvive_is_one_line_error():
    if importlib.util.find_spec("pysurvive") is not None:
        pytest.skip("pysurvive is importable here, so it cannot be missing")
    src = SurviveTrackerSource(TrackerConfig(dict(ROLES)))
    with pytest.raises(DeviceError) as err:
        src.start(lambda s: None)
    msg = str(err.value)
    assert "\n" not in msg and "pysurvive" in msg and "backend=survive" in msg
    if sys.version_info >= (3, 11):
        assert "--python-version 3.10 --implementation cp --target DIR pysurvive==1.1.21" in msg
    assert src.child_pid is None and src.health().state == "stopped"


def test_unloadable_child_target_is_one_line_error():
    src = ChildTrackerSource(config(), "drivers.no_such_tracker_module:run")
    with pytest.raises(DeviceError) as err:
        src.start(lambda s: None)
    assert "drivers.no_such_tracker_module" in str(err.value) and "\n" not in str(err.value)


def test_replay_round_trip(tmp_path: Path):
    path = tmp_path / "poses.csv"
    src = SyntheticTrackerSource(Scene(), rate_hz=200.0, config=config())
    with PoseFileWriter(path) as writer:
        src.start(writer)
        wait_for(lambda: len(src.sent) >= 120, what="poses")
        src.stop()
    rec = read_pose_file(path)
    assert len(rec.t_ns) == len(src.sent)
    assert [p.serial for p in src.sent] == rec.serial
    assert np.array_equal(rec.t_ns, [p.true_time_ns for p in src.sent])
    assert np.array_equal(rec.position, [p.position for p in src.sent])
    assert np.array_equal(rec.quaternion, [p.quaternion for p in src.sent])

    got: list[Sample] = []
    replay = ReplayTrackerSource(config(), path)
    t0 = time.monotonic()
    replay.start(got.append)
    assert replay.done.wait(10.0)
    took = time.monotonic() - t0
    replay.stop()
    span = (rec.t_ns[-1] - rec.t_ns[0]) / 1e9
    assert span * 0.95 <= took <= span + 1.0  # paced in real time
    assert len(got) == len(rec.t_ns)
    for i, s in enumerate(got):
        assert s.payload.serial == rec.serial[i] and s.stream == f"tracker/{ROLES[rec.serial[i]]}"
        assert s.device_time_ns == rec.t_ns[i]
        assert np.array_equal(s.payload.position, rec.position[i])
        assert np.array_equal(s.payload.quaternion, rec.quaternion[i])


def test_replay_bad_files_are_one_line_errors(tmp_path: Path):
    with pytest.raises(DeviceError, match="cannot read the pose file"):
        ReplayTrackerSource(config(), tmp_path / "absent.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text("t_ns,serial,px,py,pz,qx,qy,qz,qw,tracking\n1,A,0,0,0,0,0,0,1,1\n2,A,x,0,0\n")
    with pytest.raises(DeviceError, match="line 3") as err:
        read_pose_file(bad)
    assert "\n" not in str(err.value)


def test_factory_picks_backend(tmp_path: Path):
    with pytest.raises(DeviceError, match="emulated"):  # emulators are built by uvta.sim
        open_tracker_source(config())
    assert isinstance(open_tracker_source(TrackerConfig(dict(ROLES))), SurviveTrackerSource)
    with pytest.raises(DeviceError, match="replay_path"):
        open_tracker_source(TrackerConfig(dict(ROLES), backend="replay"))


def test_real_libsurvive_context_starts_and_stops(tmp_path: Path, pysurvive_dir: str):
    cfg = TrackerConfig(
        dict(ROLES),
        survive_args=["--configfile", str(tmp_path / "config.json")],
        survive_path=pysurvive_dir or None,
        tracking_loss_timeout_s=5.0,
    )
    src = SurviveTrackerSource(cfg)
    src.start(lambda s: None)
    try:
        h = src.health()
        assert h.extra["child_clock"] == "survive run time" and h.extra["child_exits"] == 0
        time.sleep(0.5)
        assert src.health().extra["child_exits"] == 0  # polling without hardware is fine
    finally:
        t0 = time.monotonic()
        src.stop()
    assert time.monotonic() - t0 < 5.0 and src.child_pid is None
