"""A newcomer's first `uvta-capture --sim`: the simulated camera renders outside the
recorder's interpreter, and Ctrl-C (SIGINT to the whole process group, as a terminal sends
it) finishes the episode cleanly without the emulators' children dying of it."""

from __future__ import annotations

import contextlib
import hashlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from uvta.archive.reader import open_episode
from uvta.archive.writer import is_finished
from uvta.capture.setup import open_named_rig
from uvta.drivers.base import Sample
from uvta.sim.camera_emulator import RenderedSource
from uvta.sim.scene import Scene, SceneConfig


def test_the_simulated_camera_renders_in_its_own_process() -> None:
    session = open_named_rig("sim", seed=0)
    camera = next(d for d in session.devices if d.stream == "camera/wrist")
    got: list[Sample] = []
    enough = threading.Event()

    def sink(sample: Sample) -> None:
        got.append(sample)
        if len(got) >= 31:
            enough.set()

    try:
        camera.start(sink)
        assert enough.wait(20.0), f"{len(got)} frames in 20 s"
        # CPU of this whole process (every thread) over 30 frames: rendering a 640x480
        # fisheye frame and encoding it costs ~15 ms; taking its bytes well under one
        cpu0, n0 = time.process_time(), len(got)
        while len(got) < n0 + 30:
            time.sleep(0.05)
        per_frame_ms = (time.process_time() - cpu0) / (len(got) - n0) * 1e3
    finally:
        camera.stop()
        frames = list(session.sim.camera.log)
        t0 = session.sim.scene_t0_ns
        session.close()
    assert per_frame_ms < 4.0, f"{per_frame_ms:.1f} ms of recorder CPU per frame"
    # The bytes are those the renderer makes in-process for the frame's buffer timestamp.
    reference = RenderedSource(Scene(SceneConfig(seed=0)), 640, 480)
    sent = {f.capture_ns: f.sha1 for f in frames if f.delivered}
    for sample in (got[1], got[-1]):
        assert sample.device_time_ns in sent  # the buffer timestamp is the capture time
        jpeg = sample.payload.jpeg
        assert hashlib.sha1(jpeg).hexdigest() == sent[sample.device_time_ns]
        assert jpeg == reference.render_jpeg((sample.device_time_ns - t0) / 1e9)


def _capture(out: Path, *extra: str, stdin: int | None = subprocess.DEVNULL) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "uvta.capture.cli", "--task", "liquid_transfer", "--sim"]
    cmd += ["--warmup", "0.5", "--out", str(out), *extra]
    return subprocess.Popen(
        cmd,
        stdin=stdin,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, as a terminal's foreground job
    )


def _end_group(proc: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)


def test_ctrl_c_to_the_process_group_finishes_the_episode_cleanly(tmp_path: Path) -> None:
    proc = _capture(tmp_path, "--episodes", "1", "--duration", "60")
    err: list[str] = []
    recording = threading.Event()

    def read() -> None:
        for line in proc.stderr:  # type: ignore[union-attr]
            err.append(line)
            if line.startswith("recording "):
                recording.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert recording.wait(180.0), "".join(err)
        time.sleep(2.0)
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in the terminal does
        out, _ = proc.communicate(timeout=120.0)
        reader.join(5.0)
    finally:
        _end_group(proc)
    text = "".join(err) + out
    assert proc.returncode == 0, text
    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text
    [path] = list(tmp_path.rglob("*.mcap"))
    assert is_finished(path)
    summary = open_episode(path).summary
    problems = summary["problems"]
    for said in ("died", "SIGINT", "stopped", "unplugged", "exited"):
        assert said not in problems, problems
    assert 1.0 < float(summary["duration_s"]) < 30.0, summary
