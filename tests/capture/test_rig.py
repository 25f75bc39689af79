"""The rig file: typed sections, missing sections disable devices, errors name key and line."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uvta.capture.rig import ExoSection, RigFileError, load_rig, parse_rig

EXAMPLE = """\
[fsr]      # port = any pyserial URL or path; rate_hz
port = "/dev/ttyACM0"
rate_hz = 1000
[exo]      # interface/channel/bitrate as python-can takes them; rate_hz
interface = "socketcan"
channel = "can0"
bitrate = 1000000
rate_hz = 500
[camera]   # source = device index, /dev/videoN or a video file
source = 0
width = 1280
height = 800
fps = 60
[trackers] # backend = "survive" or "replay"; roles by serial
backend = "survive"
reference_serial = "LHR-00000000"
wrist_serial = "LHR-00000001"
"""


def test_the_documented_example_parses() -> None:
    rig = parse_rig(EXAMPLE, "rig.toml")
    assert rig.fsr.port == "/dev/ttyACM0" and rig.fsr.rate_hz == 1000
    assert rig.exo == ExoSection(interface="socketcan", channel="can0", bitrate=1_000_000)
    assert rig.camera.source == 0 and (rig.camera.width, rig.camera.height) == (1280, 800)
    assert rig.trackers.wrist_serial == "LHR-00000001"


def test_a_missing_section_disables_the_device() -> None:
    rig = parse_rig('[fsr]\nport = "loop://"\n')
    assert rig.fsr is not None and rig.exo is None and rig.camera is None
    assert rig.trackers is None


def test_unknown_key_names_the_key_and_line() -> None:
    text = EXAMPLE.replace("fps = 60", "fsp = 60")
    with pytest.raises(RigFileError, match=r"rig.toml:13: unknown key 'fsp' in \[camera\]"):
        parse_rig(text, "rig.toml")


def test_wrong_type_names_the_key_line_and_expected_type() -> None:
    text = EXAMPLE.replace("rate_hz = 500", 'rate_hz = "fast"')
    with pytest.raises(RigFileError, match=r"rig.toml:8: \[exo\] rate_hz = 'fast' must be an int"):
        parse_rig(text, "rig.toml")


def test_unknown_section_and_bad_toml_are_one_line_errors() -> None:
    with pytest.raises(RigFileError, match=r"unknown section \[gloves\]"):
        parse_rig("[gloves]\nx = 1\n", "r.toml")
    with pytest.raises(RigFileError, match="not valid TOML"):
        parse_rig("[fsr\nport=1", "r.toml")


def test_camera_source_may_be_a_path_and_rates_must_be_positive() -> None:
    assert parse_rig('[camera]\nsource = "/dev/video2"\n').camera.source == "/dev/video2"
    with pytest.raises(RigFileError, match="must be positive"):
        parse_rig("[fsr]\nrate_hz = 0\n")


def test_camera_capture_queue_defaults_to_eight_buffers_and_may_be_set() -> None:
    assert parse_rig("[camera]\n").camera.buffers == 8  # 130 ms of grab-thread lateness at 60 fps
    assert parse_rig("[camera]\nbuffers = 16\n").camera.buffers == 16
    with pytest.raises(RigFileError, match=r"\[camera\] buffers must be positive"):
        parse_rig("[camera]\nbuffers = 0\n")


def test_missing_file_says_what_to_do(tmp_path: Path) -> None:
    with pytest.raises(RigFileError, match=r"rig file not found.*--sim"):
        load_rig(tmp_path / "nope.toml")


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=300))
def test_arbitrary_text_only_ever_gives_a_rig_or_a_rig_file_error(text: str) -> None:
    try:
        parse_rig(text)
    except RigFileError as e:
        assert "\n" not in str(e).strip() or "TOML" in str(e)


# --- the rig calibration's exo section, applied where capture reads the exoskeleton ---------


def _exo_rig(tmp_path: Path, name: str, extra: str = "") -> tuple[Path, str]:
    channel = f"uvta-exo-{name}-{os.getpid()}"
    rig = tmp_path / f"{name}.toml"
    rig.write_text(f'[exo]\ninterface = "virtual"\nchannel = "{channel}"\nrate_hz = 100\n{extra}')
    return rig, channel


def _record(tmp_path: Path, name: str, calibration: Path | None, extra: str = "") -> int:
    from uvta.capture.cli import main
    from uvta.sim.exo_emulator import EmulatorConfig, EncoderNodes

    rig, channel = _exo_rig(tmp_path, name, extra)
    nodes = EncoderNodes.on_virtual(channel, EmulatorConfig(seed=3)).start()
    argv = ["--task", "exo_cal", "--rig", str(rig), "--out", str(tmp_path / name)]
    argv += ["--episodes", "1", "--duration", "0.6", "--warmup", "0"]
    if calibration is not None:
        argv += ["--calibration", str(calibration)]
    try:
        return main(argv)
    finally:
        nodes.stop()


def _exo_messages(root: Path) -> tuple[np.ndarray, np.ndarray, dict]:
    from uvta.archive.reader import open_episode

    (path,) = root.rglob("*.mcap")
    ep = open_episode(path)
    msgs = [m.message for m in ep.messages(["/exo/encoders"])]
    angles = np.array([list(m.angles) for m in msgs])
    counts = np.array([list(m.counts) for m in msgs])
    return angles, counts, json.loads(ep.session["rig"])


def _calibration_file(tmp_path: Path, zero: np.ndarray, direction: np.ndarray) -> Path:
    """A rig calibration as `uvta-calibrate exo` and `extrinsics` write it."""
    from uvta.calibration.exo import ExoResult
    from uvta.rig_calibration import update_section

    res = ExoResult(zero, direction, np.zeros((2, 22)), ["flat", "fist"], np.ones(22, bool))
    path = tmp_path / "rig-calibration.json"
    update_section(path, "exo", res.to_dict(), "test poses", {"wrist_T_tracker": np.eye(4)})
    update_section(path, "extrinsics", {}, "test", {"wrist_T_camera": np.eye(4)})
    return path


def test_capture_applies_the_rig_calibrations_exo_section(tmp_path: Path) -> None:
    zero, direction = np.zeros(22), np.ones(22)
    zero[5], zero[21], direction[7] = 0.3, -1.2, -1.0  # index_MCP_FE, little_DIP, index_PIP
    cal = _calibration_file(tmp_path, zero, direction)
    assert _record(tmp_path, "raw", None) == 0
    assert _record(tmp_path, "cal", cal) == 0

    def raw(counts: np.ndarray) -> np.ndarray:  # the document's formula, typed here
        a = counts * (2 * np.pi / 16384)
        return np.where(a > np.pi, a - 2 * np.pi, a)

    angles, counts, rig = _exo_messages(tmp_path / "raw")
    assert len(angles) > 20 and rig["exo_calibration"] == "none"
    np.testing.assert_allclose(angles, raw(counts), atol=1e-12)
    angles, counts, rig = _exo_messages(tmp_path / "cal")
    assert len(angles) > 20
    np.testing.assert_allclose(angles, direction * (raw(counts) - zero), atol=1e-12)
    cal_id = json.loads(cal.read_text())["calibration_id"]
    assert rig["exo_calibration"].startswith(f"rig calibration {cal_id}, section exo")


def test_a_differing_exo_toml_beside_the_rig_calibration_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from uvta.drivers.exo_codec import ExoCalibration

    cal = _calibration_file(tmp_path, np.full(22, 0.1), np.ones(22))
    toml = tmp_path / "exo.toml"
    ExoCalibration().dump(toml)
    assert _record(tmp_path, "both", cal, f'calibration = "{toml}"\n') == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "exo TOML" in err and "remove [exo] calibration" in err


def test_survive_args_are_a_list_of_strings_passed_to_the_tracker_backend() -> None:
    from uvta.capture.devices import tracker_driver

    text = EXAMPLE + 'survive_args = ["--simulator", "--v", "100"]\nsurvive_path = "pkg"\n'
    rig = parse_rig(text, "rig.toml")
    assert rig.trackers.survive_args == ["--simulator", "--v", "100"]
    source = tracker_driver(rig.trackers)
    assert source.config.survive_args == ["--simulator", "--v", "100"]
    assert source.config.survive_path == "pkg"
    bad = EXAMPLE + 'survive_args = ["--v", 100]\n'
    line = r"rig.toml:18: \[trackers\] survive_args = .* must be a list of strings"
    with pytest.raises(RigFileError, match=line):
        parse_rig(bad, "rig.toml")
