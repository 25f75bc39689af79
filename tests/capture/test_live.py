"""The live view: decimated, never in the recorder's way, readable back with Rerun's tools."""

from __future__ import annotations

import io
import os
import re
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from uvta.archive.reader import open_episode
from uvta.archive.topics import DIAGNOSTICS
from uvta.capture.live import LiveConfig, LiveView, builder_for, open_live
from uvta.capture.recorder import Recorder
from uvta.capture.rerun_log import (
    EXO_HAND,
    HEATMAP,
    IMAGE,
    JOINTS,
    SHARPA_HAND,
    TAXELS,
    WRIST_ENTITY,
    Rates,
    blueprint,
)
from uvta.capture.viewer import ViewerError, ViewerServer, new_recording, rerun_binary
from uvta.drivers.base import CameraFrame, ExoReading, FsrReading, Sample, TrackerPose
from uvta.ik.exo_retarget import ExoRetargeter
from uvta.sim.camera_emulator import RenderedSource
from uvta.sim.rig import simulated_calibration
from uvta.sim.scene import Scene, matrix_pose

T0 = 1_800_000_000_000_000_000
SECONDS = 2.0
CAMERA_PERIOD_NS = 33_333_333  # 30 fps


def scripted_samples(seconds: float = SECONDS) -> list[Sample]:
    """The rig's streams at their real rates from the scripted scene, in arrival order.

    FSR 1 kHz, exo 500 Hz, both trackers 250 Hz, camera 30 fps; arrival = device time plus a
    seeded delivery delay, so the recorder's capture clocks have work to do.
    """
    scene = Scene()
    cam = RenderedSource(scene, 160, 120, 30)
    rng = np.random.default_rng(7)
    out: list[Sample] = []
    frame = 0
    for k in range(int(seconds * 1000)):
        ns = T0 + k * 1_000_000
        t = k / 1000

        def add(stream: str, seq: int, payload: object, dev_ns: int = ns) -> None:
            delay = int(rng.exponential(300_000)) + 100_000
            out.append(Sample(stream, seq, dev_ns, dev_ns + delay, payload))

        add("fsr", k, FsrReading(scene.fsr_counts(t)))
        if k % 2 == 0:
            add("exo", k // 2, ExoReading(scene.joints(t), np.zeros(22, np.uint16), k // 2 % 256))
        if k % 4 == 0:
            for role in ("reference", "wrist"):
                p, q = matrix_pose(scene.tracker_pose(role, t))
                add(f"tracker/{role}", k // 4, TrackerPose(role, f"LHR-{role}", p, q))
        cam_ns = T0 + frame * CAMERA_PERIOD_NS
        if cam_ns <= ns:
            jpeg = cam.render_jpeg((cam_ns - T0) / 1e9)
            add("camera/wrist", frame, CameraFrame(jpeg, 160, 120), cam_ns)
            frame += 1
    out.sort(key=lambda s: s.host_arrival_ns)
    return out


@pytest.fixture(scope="module")
def samples() -> list[Sample]:
    return scripted_samples()


def _record(path: Path, samples: list[Sample], on_sample: object = None) -> Recorder:
    rec = Recorder([], builder_for(simulated_calibration()), on_sample=on_sample)  # type: ignore[arg-type]
    rec.epoch_offset_ns = 0  # device times are already epoch ns; identical in both runs
    rec.start()
    rec.start_episode(path, {"uvta.session": {"task": "t", "episode_id": path.stem}})
    for s in samples:
        rec.sink(s)
    rec.stop_episode()
    rec.close()
    return rec


def _content(path: Path) -> list[tuple[str, int, int, bytes]]:
    """Every message but the once-a-second diagnostics (stamped by the wall clock)."""
    return [
        (m.topic, m.log_time_ns, m.publish_time_ns, m.message)
        for m in open_episode(path).messages(decode=False)
        if m.topic != DIAGNOSTICS
    ]


def test_live_view_leaves_the_episode_file_identical(
    tmp_path: Path, samples: list[Sample], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    plain = tmp_path / "plain.mcap"
    _record(plain, samples)
    out = io.StringIO()
    live = open_live(None, builder_for(simulated_calibration()), out=out)  # served locally
    try:
        with_live = tmp_path / "live.mcap"
        _record(with_live, samples, live.on_sample)
    finally:
        live.close()
    assert re.search(r"live view: open http://127\.0\.0\.1:\d+/\?url=", out.getvalue())
    assert live.stats.offered == len(samples)
    assert live.stats.logged > 0 and live.stats.errors == 0
    a, b = _content(plain), _content(with_live)
    assert len(a) > 4000
    assert a == b  # same messages, same times, same bytes, same order


def _listening_addresses(port: int) -> set[str]:
    addrs = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            ip, p = local.rsplit(":", 1)
            if state == "0A" and int(p, 16) == port:  # 0A = LISTEN
                addrs.add(ip)
    return addrs


def test_served_viewer_listens_on_localhost_only() -> None:
    server = ViewerServer(grpc_port=0, web_port=0)
    try:
        for port in (server.grpc_port, server.web_port):
            assert _listening_addresses(port) == {"0100007F"}  # 127.0.0.1, nothing else
        with urllib.request.urlopen(server.web_url, timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read(4096).lower()
    finally:
        server.close()


def test_live_rrd_has_decimated_entities(tmp_path: Path, samples: list[Sample], rrd_rows) -> None:
    rrd = tmp_path / "live.rrd"
    rec = new_recording("live-test", "live test")
    rec.save(rrd, default_blueprint=blueprint(live=True))
    live = LiveView(rec, builder_for(simulated_calibration()), config=LiveConfig(queue_size=10**5))
    live.start()
    for s in sorted(samples, key=lambda s: s.device_time_ns):
        live.on_sample(s, s.device_time_ns)  # capture time = device time here
    live.close()
    assert live.stats.dropped == 0 and live.stats.errors == 0
    rows, span = rrd_rows(rrd)
    # Kept once 90% of the period has passed: 30 fps at 15 -> every 2nd frame; 1 kHz at 60 Hz
    # -> every 15th; 500 Hz at 60 -> every 8th; 250 Hz poses at 30 -> every 8th; the heat map
    # and the hand drawing at 30 Hz -> every 2nd of the kept FSR and exo samples.
    assert rows[f"/{IMAGE}"] == 30
    assert rows[f"/{TAXELS}"] == 134
    assert rows[f"/{JOINTS}"] == 125
    assert rows[f"/{WRIST_ENTITY}"] == 63
    assert rows[f"/{HEATMAP}"] == 67
    assert rows[f"/{EXO_HAND}"] == 63
    assert span[f"/{TAXELS}"] == (T0, T0 + 133 * 15 * 1_000_000)
    assert span[f"/{IMAGE}"] == (T0, T0 + 58 * CAMERA_PERIOD_NS)
    assert rr.chunk.RrdReader(rrd).blueprints(), "the layout travels with the recording"
    verify = [rerun_binary(), "rrd", "verify", str(rrd)]
    assert subprocess.run(verify, capture_output=True, timeout=120).returncode == 0


def test_the_live_hand_is_retargeted_with_the_capture_times(
    tmp_path: Path, samples: list[Sample], rrd_rows
) -> None:
    from uvta.ik import SharpaIK, load_exo

    ik = SharpaIK()
    solve_ik, dts = ik.solve, []

    def solve_seen(tips: np.ndarray, q_prev: np.ndarray | None = None, dt: float | None = None):
        dts.append(dt)
        assert tips.shape == (5, 4, 4)  # poses: the fingertip directions count too
        return solve_ik(tips, q_prev, dt)

    ik.solve = solve_seen  # type: ignore[method-assign]
    solve = ExoRetargeter(load_exo(), ik)
    seen: list[tuple[int, float | None]] = []

    def hook(angles: np.ndarray, capture_ns: int) -> np.ndarray:
        q = solve(angles, capture_ns).q
        seen.append((capture_ns, dts[-1]))
        return q

    rrd = tmp_path / "live.rrd"
    rec = new_recording("live-hand", "live hand")
    rec.save(rrd)
    live = LiveView(rec, builder_for(simulated_calibration()), retarget=hook)
    live.start()
    exo = sorted((s for s in samples if s.stream == "exo"), key=lambda s: s.device_time_ns)
    for s in exo:
        live.on_sample(s, s.device_time_ns)
    live.close()
    rows, _ = rrd_rows(rrd)
    assert rows[f"/{SHARPA_HAND}"] == rows[f"/{EXO_HAND}"] == len(seen) > 10
    times = [t for t, _ in seen]
    assert times == sorted(times) and set(times) <= {s.device_time_ns for s in exo}
    # the IK is told the time between drawn samples (the 30 Hz drawing rate), so its
    # temporal term and rate limit act; the first of the stream has none
    assert seen[0][1] is None
    np.testing.assert_allclose([d for _, d in seen[1:]], np.diff(times) / 1e9, rtol=1e-9)


def test_full_queue_drops_the_oldest_and_counts(tmp_path: Path) -> None:
    rec = new_recording("drops", "drops")
    rec.save(tmp_path / "drops.rrd")
    every = Rates(image_hz=None, series_hz=None, spatial_hz=None, transform_hz=None)
    live = LiveView(rec, builder_for(None), config=LiveConfig(rates=every, queue_size=4))
    counts = np.zeros(20, np.uint16)
    started = time.perf_counter()
    for k in range(10):  # nobody is logging yet: the queue fills
        live.on_sample(Sample("fsr", k, T0 + k, T0 + k, FsrReading(counts)), T0 + k)
    assert time.perf_counter() - started < 0.5  # appends, no waiting
    assert (live.stats.queued, live.stats.dropped) == (10, 6)
    assert [s.seq for s, _ in live._queue] == [6, 7, 8, 9]  # the newest stay
    live.start()
    live.close()
    assert live.stats.logged == 4


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the viewer's --save stream
def test_live_url_streams_to_a_running_viewer(
    tmp_path: Path, samples: list[Sample], rrd_rows
) -> None:
    rrd = tmp_path / "received.rrd"
    port = _free_port()
    viewer = _grpc_viewer(port, "--save", str(rrd))
    try:
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        live = open_live(url, builder_for(simulated_calibration()), out=io.StringIO())
        for s in samples[: len(samples) // 2]:
            live.on_sample(s, s.device_time_ns)
        live.close()
        time.sleep(0.5)
    finally:
        viewer.terminate()
        viewer.wait(timeout=10)
    rows, _ = rrd_rows(rrd)
    for entity in (IMAGE, TAXELS, JOINTS, WRIST_ENTITY, HEATMAP, EXO_HAND):
        assert rows[f"/{entity}"] > 0, entity


def _grpc_viewer(port: int, *extra: str) -> subprocess.Popen:
    """A stand-in viewer: the rerun binary serving gRPC on 127.0.0.1."""
    cmd = [rerun_binary(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port), *extra]
    viewer = subprocess.Popen(cmd, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 15
    while not _listening_addresses(port) and time.monotonic() < deadline:
        time.sleep(0.05)
    return viewer


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_viewer_that_goes_away_is_not_buffered_for(samples: list[Sample]) -> None:
    port = _free_port()
    viewer = _grpc_viewer(port)
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    config = LiveConfig(health_interval_s=0.1)
    live = open_live(url, builder_for(simulated_calibration()), config=config, out=io.StringIO())
    try:
        for s in samples[:1000]:
            live.on_sample(s, s.device_time_ns)
        viewer.terminate()
        viewer.wait(timeout=10)
        deadline = time.monotonic() + 10
        while live.viewer_up and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not live.viewer_up
        logged, dropped = live.stats.logged, live.stats.dropped
        for s in samples[1000:]:
            live.on_sample(s, s.device_time_ns)
        deadline = time.monotonic() + 10
        while live._queue and time.monotonic() < deadline:
            time.sleep(0.05)
        assert live.stats.logged == logged  # nothing more handed to the SDK
        assert live.stats.dropped > dropped
    finally:
        started = time.monotonic()
        live.close()
        viewer.kill()
    assert time.monotonic() - started < 15


def test_a_wrong_viewer_url_is_one_line() -> None:
    with pytest.raises(
        ViewerError, match=r"http://example: not a Rerun viewer URL; use rerun\+http"
    ):
        open_live("http://example", builder_for(None), out=io.StringIO())
    with pytest.raises(ViewerError, match=r"no Rerun viewer answers there; start one"):
        open_live(f"rerun+http://127.0.0.1:{_free_port()}/proxy", builder_for(None))


def test_uvta_capture_live_serves_while_recording(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    cmd = [sys.executable, "-m", "uvta.capture.cli", "--task", "pour", "--sim", "--live"]
    cmd += ["--episodes", "1", "--duration", "2", "--warmup", "0.5", "--out", str(tmp_path)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen: dict[str, object] = {}
    lines: list[str] = []

    def watch() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            m = re.search(r"open (http://127\.0\.0\.1:(\d+)/\S+)", line)
            if m:
                try:
                    with urllib.request.urlopen(m.group(1), timeout=10) as r:
                        seen["status"] = r.status
                    seen["addrs"] = _listening_addresses(int(m.group(2)))
                except OSError as e:
                    seen["error"] = e

    t = threading.Thread(target=watch)
    t.start()
    try:
        proc.wait(timeout=90)
    finally:
        proc.kill()
        t.join(10)
    assert proc.returncode == 0, "".join(lines)
    assert seen.get("status") == 200 and seen.get("addrs") == {"0100007F"}, seen
    (path,) = tmp_path.rglob("*.mcap")
    topics = open_episode(path).topics()
    for topic in ("/tactile/fsr", "/exo/encoders", "/camera/wrist/image", "/tf"):
        assert topics[topic].count > 0, topic
