"""uvta-review: a simulated episode as a Rerun recording, served, and in the summary table."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import rerun as rr

from uvta.archive.reader import open_episode
from uvta.capture import review
from uvta.capture.rerun_log import (
    EPISODE_INFO,
    EXO_HAND,
    HEALTH_STATUS,
    HEATMAP,
    IMAGE,
    JOINTS,
    TAXELS,
    WRIST_ENTITY,
)
from uvta.capture.viewer import rerun_binary
from uvta.sim.rig import simulated_calibration

NO_DISPLAY = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}


@pytest.fixture(scope="module")
def archive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An archive folder holding one episode recorded from the simulated rig."""
    root = tmp_path_factory.mktemp("archive")
    cmd = [sys.executable, "-m", "uvta.capture.cli", "--task", "pour", "--sim", "--episodes", "1"]
    cmd += ["--duration", "2.5", "--warmup", "0.5", "--out", str(root)]
    done = subprocess.run(cmd, env=NO_DISPLAY, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return root


def _episode(root: Path) -> Path:
    (path,) = root.rglob("*.mcap")
    return path


def test_save_writes_every_sample_on_the_capture_timeline(
    archive: Path, tmp_path: Path, rrd_rows
) -> None:
    path = _episode(archive)
    rrd = tmp_path / "ep.rrd"
    assert review.main([str(path), "--save", str(rrd)]) == 0
    ep = open_episode(path)
    times: dict[str, list[int]] = {}
    for m in ep.messages():
        times.setdefault(m.topic, []).append(m.publish_time_ns)
    rows, span = rrd_rows(rrd)
    for entity, topic in (
        (IMAGE, "/camera/wrist/image"),
        (TAXELS, "/tactile/fsr"),
        (JOINTS, "/exo/encoders"),
        (WRIST_ENTITY, "/tf"),
        (HEALTH_STATUS, "/diagnostics"),
    ):
        n = len(times[topic])
        assert n > 0 and rows[f"/{entity}"] == n, (entity, rows[f"/{entity}"], n)
        assert span[f"/{entity}"] == (min(times[topic]), max(times[topic])), entity
    # The drawings are decimated to 30 Hz of capture time: a sample is drawn once 90% of the
    # period has passed since the last one drawn.
    drawn, last = 0, None
    for t in times["/tactile/fsr"]:
        if last is None or not 0 <= t - last < int(0.9e9 / 30):
            drawn, last = drawn + 1, t
    assert rows[f"/{HEATMAP}"] == drawn
    assert rows[f"/{EXO_HAND}"] > 0
    reader = rr.chunk.RrdReader(rrd)
    (recording,) = reader.recordings()
    assert recording.recording_id == ep.session["episode_id"]
    assert reader.blueprints(), "the layout travels with the recording"
    static = {c.entity_path for c in reader.stream().to_chunks() if c.is_static}
    assert f"/{EPISODE_INFO}" in static
    verify = subprocess.run([rerun_binary(), "rrd", "verify", str(rrd)], capture_output=True)
    assert verify.returncode == 0, verify.stderr


def test_save_several_episodes_writes_one_recording_each(archive: Path, tmp_path: Path) -> None:
    first = _episode(archive)
    second = tmp_path / "second.mcap"
    shutil.copy(first, second)
    out = tmp_path / "rrd"
    assert review.main([str(first), str(second), "--save", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted([f"{first.stem}.rrd", "second.rrd"])


def test_web_serves_the_episode_on_localhost(archive: Path) -> None:
    cmd = [sys.executable, "-m", "uvta.capture.review", str(_episode(archive)), "--web"]
    proc = subprocess.Popen(cmd, env=NO_DISPLAY, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        m = re.search(r"open (http://127\.0\.0\.1:\d+/\S+)", line)
        assert m, line
        with urllib.request.urlopen(m.group(1), timeout=10) as r:
            assert r.status == 200
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        proc.kill()
        proc.wait()


def test_summary_lists_the_episodes_of_a_folder(archive: Path, tmp_path: Path) -> None:
    root = tmp_path / "root"
    shutil.copytree(archive, root)
    good = _episode(root)
    shutil.copy(good, good.with_name("old.mcap.discarded"))  # never listed
    cut = good.with_name("cut.mcap")
    data = good.read_bytes()
    cut.write_bytes(data[: len(data) // 2])  # a killed recording, not yet repaired
    done = subprocess.run(
        [sys.executable, "-m", "uvta.capture.review", "--summary", str(root)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].split()[:4] == ["episode", "task", "date", "duration"]
    assert lines[-1] == f"2 episode(s) under {root}"
    assert not any("old" in line for line in lines)
    (row,) = [line for line in lines if line.startswith(good.stem)]
    ep = open_episode(good)
    s = ep.summary
    duration = float(s["duration_s"])
    assert f"pour  {ep.session['start_time'][:16].replace('T', ' ')}" in row
    assert f"{duration:.1f} s" in row
    fsr_rate = int(s["samples.fsr"]) / duration
    assert f"fsr {fsr_rate:.0f}" in row and "camera/wrist" in row and "tracker/wrist" in row
    assert simulated_calibration().calibration_id in row
    assert f"{good.stat().st_size / 1e6:.1f} MB" in row
    assert ("DEGRADED" if s["degraded"] == "true" else " ok ") in row
    (bad,) = [i for i, line in enumerate(lines) if line.startswith("cut ")]
    assert "UNREADABLE" in lines[bad] and "uvta-repair" in lines[bad + 1]


def test_user_mistakes_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert review.main([str(tmp_path / "missing.mcap"), "--save", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no such episode file" in err
    assert review.main(["--summary", str(tmp_path / "nowhere")]) == 2
    assert "no such folder" in capsys.readouterr().err


def test_no_display_and_no_output_says_what_to_use(
    archive: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    started = time.monotonic()
    assert review.main([str(_episode(archive))]) == 2
    assert "--web" in capsys.readouterr().err and time.monotonic() - started < 30
