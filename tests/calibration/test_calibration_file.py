"""The rig calibration file: one versioned document, each calibration replacing its section."""

import json
from pathlib import Path

import numpy as np
import pytest

from uvta.rig_calibration import CalibrationError, RigCalibration, load_document, update_section
from uvta.sim.scene import WRIST_T_CAMERA, WRIST_T_TRACKER

TRANSFORMS = {"wrist_T_tracker": WRIST_T_TRACKER, "wrist_T_camera": WRIST_T_CAMERA}


def test_sections_accumulate_and_the_newest_replaces_its_own(tmp_path: Path) -> None:
    path = tmp_path / "rig-a.json"
    update_section(path, "intrinsics", {"rms_px": 0.2}, "views/ sha256:1")
    update_section(path, "fsr", {"rest_level": [50.0] * 20}, "fsr.mcap sha256:2")
    doc = update_section(path, "intrinsics", {"rms_px": 0.1}, "views/ sha256:3")
    assert doc["sections"]["intrinsics"]["rms_px"] == 0.1
    assert doc["sections"]["fsr"]["rest_level"] == [50.0] * 20
    assert doc["inputs"] == {"intrinsics": "views/ sha256:3", "fsr": "fsr.mcap sha256:2"}
    assert doc["format_version"] == 1 and doc["rig_name"] == "rig-a"
    for section in doc["sections"].values():
        assert section["date"] and section["tool_version"]
    assert json.loads(path.read_text()) == doc


def test_without_extrinsics_capture_is_told_what_to_run(tmp_path: Path) -> None:
    path = tmp_path / "rig.json"
    update_section(path, "intrinsics", {"rms_px": 0.2}, "x")
    with pytest.raises(CalibrationError, match="run uvta-calibrate extrinsics"):
        RigCalibration.load(path)


def test_extrinsics_make_a_file_capture_loads(tmp_path: Path) -> None:
    path = tmp_path / "rig.json"
    update_section(path, "intrinsics", {"rms_px": 0.2}, "x")
    doc = update_section(path, "extrinsics", {"views_used": 40}, "ep.mcap", TRANSFORMS)
    cal = RigCalibration.load(path)
    np.testing.assert_array_equal(cal.wrist_T_tracker, WRIST_T_TRACKER)
    assert cal.calibration_id == doc["calibration_id"]
    assert set(cal.sections) == {"intrinsics", "extrinsics"}
    before = cal.calibration_id
    update_section(path, "fsr", {"rest_level": [1.0] * 20}, "y")
    assert RigCalibration.load(path).calibration_id != before  # a new result, a new id


def test_not_rigid_transform_is_refused(tmp_path: Path) -> None:
    bad = WRIST_T_CAMERA * 1.1
    with pytest.raises(CalibrationError, match="not a rigid transform"):
        update_section(tmp_path / "r.json", "extrinsics", {}, "x", {"wrist_T_camera": bad})


def test_other_format_version_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "rig.json"
    path.write_text(json.dumps({"format_version": 99}))
    with pytest.raises(CalibrationError, match="format_version 99"):
        load_document(path)


def test_rig_calibration_flag_goes_before_or_after_the_command() -> None:
    from uvta.calibration.cli import DEFAULT_FILE, build_parser

    p = build_parser()
    assert p.parse_args(["fsr", "--episode", "e.mcap"]).rig_calibration == DEFAULT_FILE
    after = p.parse_args(["fsr", "--rig-calibration", "a.json", "--episode", "e.mcap"])
    before = p.parse_args(["--rig-calibration", "b.json", "fsr", "--episode", "e.mcap"])
    assert (after.rig_calibration, before.rig_calibration) == (Path("a.json"), Path("b.json"))
