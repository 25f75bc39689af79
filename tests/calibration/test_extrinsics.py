"""uvta-calibrate extrinsics: hand-eye from a simulated calibration episode, and its parts."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from uvta.calibration.cli import main
from uvta.calibration.episode_io import PoseTrack
from uvta.calibration.extrinsics import difference, load_transform, wrist_transforms
from uvta.calibration.pairing import PairingConfig, interpolate, pair
from uvta.rig_calibration import CalibrationError, RigCalibration, load_document
from uvta.sim.calibration_episode import SimEpisodeTruth
from uvta.sim.scene import WRIST_T_CAMERA, WRIST_T_TRACKER, pose_matrix


@pytest.fixture(scope="module")
def chain(
    episode: tuple[Path, SimEpisodeTruth],
    robot_file: Path,
    tmp_path_factory: pytest.TempPathFactory,
) -> dict:
    """Intrinsics from the episode, then extrinsics with them, into one rig file."""
    path, truth = episode
    work = tmp_path_factory.mktemp("extrinsics")
    rig, out = work / "rig.json", work / "extrinsics.json"
    assert main(["--rig-calibration", str(rig), "intrinsics", "--episode", str(path)]) == 0
    rc = main(
        [
            "--rig-calibration",
            str(rig),
            "extrinsics",
            "--episode",
            str(path),
            "--robot-camera-to-ee",
            str(robot_file),
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    return {"rig": rig, "out": json.loads(out.read_text()), "truth": truth, "episode": episode}


def test_hand_eye_within_0_1_deg_and_1_mm(chain: dict) -> None:
    got = np.array(chain["out"]["tracker_T_camera"])
    deg, mm = difference(chain["truth"].tracker_T_camera, got)
    assert deg < 0.1 and mm < 1.0, (deg, mm)
    deg, mm = difference(
        chain["truth"].reference_T_board, np.array(chain["out"]["reference_T_board"])
    )
    assert deg < 0.2 and mm < 2.0, (deg, mm)


def test_wrist_frame_follows_the_robot_and_capture_can_load_it(chain: dict) -> None:
    cal = RigCalibration.load(chain["rig"])  # what uvta-capture reads
    np.testing.assert_allclose(cal.wrist_T_camera, WRIST_T_CAMERA, atol=1e-12)
    deg, mm = difference(WRIST_T_TRACKER, cal.wrist_T_tracker)
    assert deg < 0.1 and mm < 1.0, (deg, mm)
    doc = load_document(chain["rig"])
    assert {"intrinsics", "extrinsics"} <= set(doc["sections"])
    assert doc["calibration_id"] == cal.calibration_id


def test_residuals_and_cross_checks_are_reported(chain: dict) -> None:
    out = chain["out"]
    assert 0.3 < out["residual_mm"]["rms"] < 3.0  # tracker noise 0.5 mm per axis shows
    assert out["reprojection_px"]["rms"] < 1.5
    names = set(out["cross_checks"])
    assert {
        "calibrateRobotWorldHandEye/shah",
        "calibrateHandEye/tsai",
        "calibrateHandEye/park",
        "calibrateHandEye/daniilidis",
    } <= names
    for c in out["cross_checks"].values():
        assert c["rotation_deg"] < 0.5 and c["translation_mm"] < 5.0


def test_lost_tracking_and_fast_frames_are_left_out(
    chain: dict,
    capsys: pytest.CaptureFixture,
    episode: tuple[Path, SimEpisodeTruth],
    robot_file: Path,
    tmp_path: Path,
) -> None:
    kinds = chain["truth"].frame_kinds
    rig = tmp_path / "rig.json"
    rig.write_text(chain["rig"].read_text())
    capsys.readouterr()
    assert (
        main(
            [
                "--rig-calibration",
                str(rig),
                "extrinsics",
                "--episode",
                str(episode[0]),
                "--robot-camera-to-ee",
                str(robot_file),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert f"tracker gap {kinds.count('lost')}" in printed
    used = {int(v.split("_")[1]) for v in load_document(rig)["sections"]["extrinsics"]["views"]}
    assert used and all(kinds[i] == "still" for i in used)


def track(times_s: list[float], positions: list[list[float]]) -> PoseTrack:
    T = np.array([pose_matrix(np.array(p), np.array([0.0, 0.0, 0.0, 1.0])) for p in positions])
    return PoseTrack("/tracker/wrist/pose", (np.array(times_s) * 1e9).astype(np.int64), T)


def test_interpolation_gap_and_speed_rules() -> None:
    t = [0.0, 0.01, 0.02, 0.03, 0.20, 0.21, 0.22, 0.23, 0.24, 0.25]
    x = [0.0, 0.0, 0.0, 0.0, 0.0, 0.001, 0.002, 0.003, 0.053, 0.103]
    tr = track(t, [[v, 0.0, 0.0] for v in x])
    poses, gap = interpolate(tr, np.array([205_000_000]))
    assert poses[0, 0, 3] == pytest.approx(0.0005) and gap[0] == pytest.approx(0.01)
    at = (np.array([0.015, 0.1, 0.215, 0.245, 0.5]) * 1e9).astype(np.int64)
    _, reasons = pair(tr, at, PairingConfig(max_gap_s=0.05, max_speed_m_s=0.5, window_s=0.01))
    assert reasons[0] == ""
    assert reasons[1].startswith("tracker gap")
    assert reasons[2] == ""  # 0.1 m/s
    assert reasons[3].startswith("fast motion")  # 5 m/s
    assert reasons[4].startswith("no tracker pose")


def test_wrist_transforms_compose_the_robot_camera() -> None:
    X = np.linalg.inv(WRIST_T_TRACKER) @ WRIST_T_CAMERA  # tracker_T_camera
    wrist_T_tracker, wrist_T_camera = wrist_transforms(X, WRIST_T_CAMERA)
    np.testing.assert_allclose(wrist_T_tracker, WRIST_T_TRACKER, atol=1e-12)
    np.testing.assert_allclose(wrist_T_camera, WRIST_T_CAMERA)


@pytest.mark.parametrize(
    "name, text",
    [
        ("bare.json", json.dumps(WRIST_T_CAMERA.tolist())),
        ("keyed.json", json.dumps({"ee_T_camera": WRIST_T_CAMERA.tolist()})),
        ("robot.toml", "ee_T_camera = " + json.dumps(WRIST_T_CAMERA.tolist())),
    ],
)
def test_robot_transform_file_formats(tmp_path: Path, name: str, text: str) -> None:
    (tmp_path / name).write_text(text)
    np.testing.assert_allclose(load_transform(tmp_path / name), WRIST_T_CAMERA)


def test_robot_transform_that_is_not_rigid_is_refused(tmp_path: Path) -> None:
    bad = WRIST_T_CAMERA.copy()
    bad[0, 0] = 2.0
    (tmp_path / "bad.json").write_text(json.dumps(bad.tolist()))
    with pytest.raises(CalibrationError, match="not a rigid transform"):
        load_transform(tmp_path / "bad.json")


def test_wrist_turned_about_one_axis_only_is_refused() -> None:
    from scipy.spatial.transform import Rotation

    from uvta.calibration.extrinsics import HandEyeView, solve_hand_eye

    views = []
    for k in range(10):
        A = np.eye(4)
        A[:3, :3] = Rotation.from_euler("z", 10.0 * k, degrees=True).as_matrix()
        A[:3, 3] = [0.01 * k, 0.0, 0.3]
        views.append(HandEyeView(f"v{k}", A, np.eye(4), np.zeros((4, 3)), np.zeros((4, 2))))
    lens = np.array([[150.0, 0, 320], [0, 150.0, 240], [0, 0, 1]])
    with pytest.raises(CalibrationError, match="about one axis only"):
        solve_hand_eye(views, lens, np.zeros(4))


def test_right_square_size_agrees_with_the_trackers_scale(chain: dict) -> None:
    out = chain["out"]
    assert abs(out["board_scale"] - 1.0) < 0.005, out["board_scale"]
    assert not any("scale" in w for w in out["warnings"])


def test_wrong_square_size_is_told_by_the_trackers_metric_motion(
    chain: dict, robot_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A 3% too large --square scales every board translation, and the hand-eye with it."""
    from uvta.calibration.charuco import BoardSpec

    path, _ = chain["episode"]
    rig, out = tmp_path / "rig.json", tmp_path / "extrinsics.json"
    rig.write_bytes(chain["rig"].read_bytes())  # the intrinsics, made with the right board
    square, marker = BoardSpec().square * 1.03, BoardSpec().marker * 1.03
    argv = ["--rig-calibration", str(rig), "extrinsics", "--episode", str(path)]
    argv += ["--robot-camera-to-ee", str(robot_file), "--out", str(out), "--accept-fit"]
    capsys.readouterr()
    assert main([*argv, "--square", str(square), "--marker", str(marker)]) == 0
    got = json.loads(out.read_text())
    assert got["board_scale"] == pytest.approx(1 / 1.03, abs=0.005)
    err = capsys.readouterr().err
    assert re.search(
        r"WARNING: the board's scale and the tracker's metric motion disagree by "
        r"-(2\.[5-9]|3\.[0-3])%",
        err,
    ), err
    assert "--square" in err and len(err.strip().splitlines()) == 1
