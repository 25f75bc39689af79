"""libsurvive itself: its simulator through the real tracker child, into an episode.

libsurvive's simulator (driver_simulator, shipped in the pysurvive wheel) flies one object,
"SM0", whose serial is empty, so its role goes by its name. It starts, as its source does,
pointing +z along (1, -1, 1) / sqrt(3); the simulator seeds its random generator, so the
flight is the same every run. Skips with the reason where pysurvive cannot load.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from uvta.drivers.base import DeviceError, Sample
from uvta.drivers.survive_child import SIM_LIGHTHOUSES, SurviveTrackerSource
from uvta.drivers.tracker import TrackerConfig

SIM_ARGS = ["--simulator", "--init-configfile", str(SIM_LIGHTHOUSES), "--configfile", "/dev/null"]
START_Z = np.array([1.0, -1.0, 1.0]) / np.sqrt(3.0)


def _config(pysurvive_dir: str, args: list[str]) -> TrackerConfig:
    return TrackerConfig(
        {"SM0": "wrist", "LHR-00000000": "reference"},
        survive_args=args,
        survive_path=pysurvive_dir or None,
        tracking_loss_timeout_s=5.0,
    )


def test_simulator_poses_come_through_the_tracker_child(pysurvive_dir: str) -> None:
    got: list[Sample] = []
    src = SurviveTrackerSource(_config(pysurvive_dir, [*SIM_ARGS, "--log", "/dev/null"]))
    src.start(got.append)
    try:
        end = time.monotonic() + 20.0
        while len(got) < 100 and time.monotonic() < end:
            time.sleep(0.05)
        h = src.health()
    finally:
        src.stop()
    assert len(got) >= 100, f"{len(got)} poses in 20 s; health: {h.message}"
    assert {s.stream for s in got} == {"tracker/wrist"}  # lighthouses are not trackers
    assert {s.payload.serial for s in got} == {"SM0"} and h.extra["child_exits"] == 0
    first = got[0].payload
    assert np.linalg.norm(first.position) < 0.01  # it starts at the origin
    z = Rotation.from_quat(first.quaternion).apply([0.0, 0.0, 1.0])  # x, y, z, w
    assert np.dot(z, START_Z) > 0.99
    t = np.array([s.device_time_ns for s in got]) / 1e9
    assert np.all(np.diff(t) > 0) and 0.2 < t[0] < 2.0  # libsurvive's run time, seconds
    rate = (len(t) - 1) / (t[-1] - t[0])
    assert 20 < rate < 1000, rate
    path = np.array([s.payload.position for s in got])
    assert np.all(np.isfinite(path)) and np.ptp(path, axis=0).max() < 5.0


def test_simulator_without_lighthouses_is_one_line_error(pysurvive_dir: str) -> None:
    src = SurviveTrackerSource(_config(pysurvive_dir, ["--simulator"]))
    with pytest.raises(DeviceError) as err:
        src.start(lambda s: None)
    msg = str(err.value)
    assert "\n" not in msg and "--init-configfile" in msg and str(SIM_LIGHTHOUSES) in msg


def test_an_episode_records_libsurvive_simulator_poses(tmp_path: Path, pysurvive_dir: str) -> None:
    from uvta.archive.reader import open_episode
    from uvta.capture.cli import main

    args = json.dumps([*SIM_ARGS, "--log", str(tmp_path / "survive.log")])
    rig = tmp_path / "rig.toml"
    rig.write_text(
        "[trackers]\n"
        'backend = "survive"\n'
        'reference_serial = "LHR-00000000"\n'
        'wrist_serial = "SM0"\n'
        f"survive_args = {args}\n"
        f"survive_path = {json.dumps(pysurvive_dir)}\n"
    )
    argv = ["--task", "survive_sim", "--rig", str(rig), "--out", str(tmp_path / "archive")]
    assert main([*argv, "--episodes", "1", "--duration", "2", "--warmup", "1"]) == 0
    (path,) = (tmp_path / "archive").rglob("*.mcap")
    ep = open_episode(path)
    poses = [m.message for m in ep.messages(["/tracker/wrist/pose"])]
    raw = [m.message for m in ep.messages(["/tracker/wrist/raw"])]
    assert len(poses) >= 40 and len(raw) == len(poses)
    assert {r.serial for r in raw} == {"SM0"}
    assert ep.topics()["/tracker/wrist/pose"].count == len(poses)
    assert all(p.frame_id == "lighthouse" for p in poses)
    xyz = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in poses])
    assert np.all(np.isfinite(xyz)) and np.ptp(xyz, axis=0).max() > 1e-3  # it moves
    assert json.loads(ep.session["rig"])["tracker"]["survive_args"][0] == "--simulator"
    assert (tmp_path / "survive.log").stat().st_size > 0  # libsurvive itself ran
