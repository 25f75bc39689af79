"""Several cameras on one rig: [camera.NAME] sections, a bare [camera] as the wrist camera,
and a rig of two video files recorded through the real camera driver into one episode."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from uvta.archive.reader import open_episode
from uvta.archive.topics import CAMERA_IMAGE, camera_image_topic
from uvta.capture.rig import CameraSection, RigFileError, parse_rig
from uvta.sim.camera_emulator import write_mjpg_video


def test_named_cameras_are_their_own_devices_and_a_bare_camera_is_the_wrist() -> None:
    rig = parse_rig('[camera.wrist]\nsource = 0\n[camera.scene]\nsource = "/dev/video2"\n')
    assert list(rig.devices) == ["camera/wrist", "camera/scene"]
    assert rig.camera == CameraSection(source=0)
    assert rig.cameras["scene"].source == "/dev/video2"
    bare = parse_rig("[camera]\nsource = 1\n[fsr]\n")
    assert list(bare.devices) == ["fsr", "camera/wrist"]  # registry order, as before
    assert bare.camera == CameraSection(source=1)


def test_the_tracker_section_has_one_name_and_reads_the_old_one() -> None:
    keys = 'reference_serial = "LHR-1"\nwrist_serial = "LHR-2"\n'
    assert parse_rig(f"[tracker]\n{keys}").trackers == parse_rig(f"[trackers]\n{keys}").trackers
    assert list(parse_rig(f"[trackers]\n{keys}").devices) == ["tracker"]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("[camera]\nsource = 0\n[camera.scene]\nsource = 1\n", r"mixes keys and named"),
        ("[camera.Scene]\nsource = 1\n", r"r.toml:1: \[camera.Scene\]: a camera name is lower"),
        ("[camera.scene]\nfsp = 30\n", r"r.toml:2: unknown key 'fsp' in \[camera.scene\]"),
        ("[camera.scene]\nfps = 0\n", r"\[camera.scene\] fps must be positive"),
    ],
)
def test_camera_instance_mistakes_are_one_line_errors(text: str, match: str) -> None:
    with pytest.raises(RigFileError, match=match) as e:
        parse_rig(text, "r.toml")
    assert "\n" not in str(e.value)


def _video(path: Path, fps: int, shade: int, n: int) -> set[bytes]:
    frames = []
    for i in range(n):
        img = np.full((96, 128, 3), shade, np.uint8)
        img[:, i * 4 : i * 4 + 4] = 255  # each frame its own bytes
        frames.append(img)
    return set(write_mjpg_video(path, frames, fps=fps))


def test_two_video_file_cameras_record_two_image_streams_in_one_episode(tmp_path: Path) -> None:
    from uvta.capture.cli import main

    wrist = _video(tmp_path / "wrist.avi", 20, 40, 30)
    scene = _video(tmp_path / "scene.avi", 10, 200, 30)
    rig = tmp_path / "rig.toml"
    rig.write_text(
        f'[camera.wrist]\nsource = "{tmp_path / "wrist.avi"}"\n'
        f'[camera.scene]\nsource = "{tmp_path / "scene.avi"}"\n'
    )
    out = tmp_path / "out"
    argv = ["--task", "two_cameras", "--rig", str(rig), "--out", str(out)]
    assert main([*argv, "--episodes", "1", "--duration", "3", "--warmup", "0"]) == 0
    (path,) = out.rglob("*.mcap")
    ep = open_episode(path)
    got = {
        name: [m.message for m in ep.messages([camera_image_topic(name)])]
        for name in ("wrist", "scene")
    }
    assert camera_image_topic("wrist") == CAMERA_IMAGE  # training's topic is the wrist's
    # each stream holds its own file's frames, byte for byte, and none of the other's
    assert {bytes(m.data) for m in got["wrist"]} <= wrist
    assert {bytes(m.data) for m in got["scene"]} <= scene
    assert {m.frame_id for m in got["wrist"]} == {"camera"}
    assert {m.frame_id for m in got["scene"]} == {"camera_scene"}
    # their own rates: 20 and 10 frames a second of the same episode
    rates = {}
    for name, msgs in got.items():
        t = np.array([m.timestamp.ToNanoseconds() for m in msgs])
        rates[name] = (len(t) - 1) / ((t[-1] - t[0]) / 1e9)
    assert rates["wrist"] == pytest.approx(20, rel=0.1)
    assert rates["scene"] == pytest.approx(10, rel=0.1)
    # and their own counts and drops in the summary, the rig description and /diagnostics
    s = ep.summary
    for name, msgs in got.items():
        assert s[f"samples.camera/{name}"] == str(len(msgs))
        assert f"drops.camera/{name}" in s
    described = json.loads(ep.session["rig"])
    assert described["camera/scene"]["source"] == str(tmp_path / "scene.avi")
    diag = [m.message for m in ep.messages(["/diagnostics"])][-1]
    assert {d.name for d in diag.devices} == {"camera/wrist", "camera/scene"}


def test_the_simulated_rig_adds_a_scene_camera_from_a_fixed_viewpoint(
    tmp_path: Path, rrd_rows
) -> None:
    import hashlib

    import cv2

    from uvta.sim.rig import SimOptions, open_sim

    session = open_sim(SimOptions(scene_camera_fps=15, exo_transport="virtual"))
    assert [d.stream for d in session.devices if d.stream.startswith("camera/")] == [
        "camera/wrist",
        "camera/scene",
    ]
    sim = session.sim
    rec = session.recorder(session.calibration, retarget=False)
    try:
        rec.start()
        rec.start_episode(tmp_path / "ep.mcap", {"uvta.session": {"task": "t"}})
        time.sleep(3.0)
        summary = rec.stop_episode()
    finally:
        rec.close()
        session.close()
    ep = open_episode(tmp_path / "ep.mcap")
    scene = [m.message for m in ep.messages([camera_image_topic("scene")])]
    wrist = [m.message for m in ep.messages([CAMERA_IMAGE])]
    assert summary.streams["camera/scene"].samples == len(scene) > 20
    # its own rate: frames 1/15 s apart on its capture times (a late one is lost, not bunched)
    t = np.array([m.timestamp.ToNanoseconds() for m in scene])
    assert np.median(np.diff(t)) == pytest.approx(1e9 / 15, rel=0.05)
    # every scene image is one the scene renderer sent, byte for byte
    sent = {e.sha1 for e in sim.scene_camera.log if e.delivered}
    assert {hashlib.sha1(bytes(m.data)).hexdigest() for m in scene} <= sent

    def changed(msgs: list) -> float:  # share of pixels that differ, first frame to last
        a, b = (
            cv2.imdecode(np.frombuffer(bytes(m.data), np.uint8), 0) for m in (msgs[0], msgs[-1])
        )
        return float((cv2.absdiff(a, b) > 40).mean())

    # standing still, the scene camera sees the room unchanged but for the hand and the cup
    # (0.5-12% of its pixels in 3 s, by where in the task the hand is); a camera that moved
    # would change most of them
    assert changed(scene) < 0.25
    assert len(wrist) > len(scene)  # the wrist camera keeps its own, faster stream
    # uvta-review draws it as its own entity, every frame (15 fps is under the 30 Hz drawing rate)
    from uvta.capture import review
    from uvta.capture.rerun_log import camera_entity

    assert review.main([str(tmp_path / "ep.mcap"), "--save", str(tmp_path / "ep.rrd")]) == 0
    rows, _ = rrd_rows(tmp_path / "ep.rrd")
    assert rows[f"/{camera_entity('scene')}"] == len(scene)


def test_a_scene_camera_without_the_simulated_rig_is_a_usage_error(tmp_path: Path, capsys) -> None:
    from uvta.capture.cli import main

    rig = tmp_path / "rig.toml"
    rig.write_text("[fsr]\n")
    argv = ["--task", "t", "--rig", str(rig), "--scene-camera", "--out", str(tmp_path / "o")]
    assert main(argv) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--scene-camera" in err[0] and "--sim" in err[0]
