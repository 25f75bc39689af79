"""The rig file: typed sections, missing sections disable devices, errors name key and line."""

from pathlib import Path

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
