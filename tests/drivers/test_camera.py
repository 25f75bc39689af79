"""Wrist camera driver over real OpenCV sources: an MJPG .avi on disk and the renderer."""

from __future__ import annotations

import hashlib
import itertools
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from uvta.drivers.base import DeviceError, Sample
from uvta.drivers.camera import CameraConfig, FisheyeCamera, V4L2Source, jpeg_problem, mode_error
from uvta.drivers.video_file import VideoFileSource
from uvta.sim.camera_emulator import RenderedSource, write_mjpg_video
from uvta.sim.fisheye_render import GLOVE_BGR
from uvta.sim.scene import Scene, SceneConfig

SMALL = {"width": 320, "height": 240}  # driver tests: cheap frames, same code paths


def wait_for(cond: Callable[[], bool], timeout: float = 15.0, what: str = "condition") -> None:
    """Poll `cond` until true; generous timeout so a loaded machine only slows the test."""
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


class Collector:
    """A sink that keeps samples; thread-safe length for polling."""

    def __init__(self) -> None:
        self.samples: list[Sample] = []
        self._lock = threading.Lock()

    def __call__(self, s: Sample) -> None:
        with self._lock:
            self.samples.append(s)

    def __len__(self) -> int:
        with self._lock:
            return len(self.samples)


def avi_jpeg_chunks(path: Path) -> list[bytes]:
    """The video chunks ("##dc") of an AVI file, read with a RIFF walk independent of OpenCV."""
    data = path.read_bytes()
    out: list[bytes] = []

    def walk(start: int, end: int) -> None:
        i = start
        while i + 8 <= end:
            cid, size = data[i : i + 4], int.from_bytes(data[i + 4 : i + 8], "little")
            if cid in (b"RIFF", b"LIST"):
                walk(i + 12, i + 8 + size)
            elif cid[2:] == b"dc":
                out.append(data[i + 8 : i + 8 + size])
            i += 8 + size + (size & 1)

    walk(0, len(data))
    return out


def lost(source: RenderedSource | VideoFileSource) -> int:
    return sum(not e.delivered for e in source.log)


@pytest.fixture
def scene_video(tmp_path: Path) -> tuple[Path, list[bytes]]:
    """A 50 fps MJPG .avi of 20 rendered frames, and the JPEG bytes fed to the writer."""
    src = RenderedSource(Scene(), **SMALL)
    path = tmp_path / "wrist.avi"
    jpegs = write_mjpg_video(path, (src.render_jpeg(1.5 + i / 10) for i in range(20)), fps=50)
    return path, jpegs


def test_file_frames_are_the_stored_jpeg_bytes_at_the_file_rate(scene_video) -> None:
    path, written = scene_video
    assert avi_jpeg_chunks(path) == written  # the writer stored our bytes unchanged
    source = VideoFileSource(path)
    cam = FisheyeCamera(source)
    got = Collector()
    cam.start(got)
    try:
        wait_for(lambda: len(got) >= 30, what="30 frames (file loops after 20)")
    finally:
        cam.stop()
    assert source.raw and source.fps == 50
    samples = got.samples
    for s in samples:
        assert s.payload.jpeg == written[s.seq % len(written)]
        assert (s.payload.width, s.payload.height) == (320, 240)
        assert s.stream == "camera/wrist"
        assert s.host_arrival_ns >= s.device_time_ns
    seqs = [s.seq for s in samples]
    assert seqs == sorted(set(seqs)) and seqs[0] == 0
    for a, b in itertools.pairwise(samples):
        expect = (b.seq - a.seq) * 1e9 / 50
        assert abs((b.device_time_ns - a.device_time_ns) - expect) <= 1  # exact 20 ms grid
    h = cam.health()
    assert h.dropped == lost(source) == seqs[-1] + 1 - len(seqs)
    assert h.extra["timestamp_source"] == "buffer" and h.extra["bad_jpeg"] == 0
    assert cam.device_clock == "host"
    assert h.state == "stopped"


def test_non_mjpg_video_is_decoded_and_jpeg_encoded(tmp_path: Path) -> None:
    path = tmp_path / "other.avi"
    writer = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"FFV1"), 25,
                             (64, 48))  # fmt: skip
    for i in range(5):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    source = VideoFileSource(path, fps=100)
    source.open()
    try:
        frame = source.read()
    finally:
        source.close()
    assert not source.raw
    assert frame is not None and jpeg_problem(frame.jpeg) == ""
    img = cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (48, 64, 3)


@pytest.mark.parametrize("report_counter", [True, False], ids=["counter", "timestamp-gaps"])
def test_dropped_frames_are_counted_exactly(report_counter: bool) -> None:
    source = RenderedSource(Scene(), fps=50, report_counter=report_counter, **SMALL)
    cam = FisheyeCamera(source)
    got = Collector()
    cam.start(got)
    try:
        wait_for(lambda: len(got) >= 5, what="first frames")
        source.inject_drop(4)
        wait_for(lambda: len(got) >= 15, what="frames after the first drop")
        source.inject_drop(1)
        wait_for(lambda: len(got) >= 25, what="frames after the second drop")
    finally:
        cam.stop()
    faults = [e.fault for e in source.log if not e.delivered]
    assert faults.count("dropped") == 5
    h = cam.health()
    assert h.dropped == lost(source)  # injected drops plus any queue overrun under load
    delivered = [e for e in source.log if e.delivered]
    assert [s.seq for s in got.samples] == [e.counter for e in delivered]
    assert [hashlib.sha1(s.payload.jpeg).hexdigest() for s in got.samples] == [
        e.sha1 for e in delivered
    ]


def test_a_reader_that_falls_behind_loses_frames_like_a_full_queue() -> None:
    source = RenderedSource(Scene(), fps=50, buffers=4, **SMALL)
    cam = FisheyeCamera(source)
    got = Collector()

    def slow_sink(s: Sample) -> None:
        got(s)
        if len(got) == 5:
            time.sleep(0.3)  # 15 frame periods: more than the 4 queued buffers

    cam.start(slow_sink)
    try:
        wait_for(lambda: len(got) >= 12, what="frames after the hold-up")
    finally:
        cam.stop()
    overruns = [e for e in source.log if e.fault == "overrun"]
    assert len(overruns) >= 8
    assert cam.health().dropped == lost(source)


def test_stall_is_reported_then_recovers() -> None:
    source = RenderedSource(Scene(), fps=50, **SMALL)
    cam = FisheyeCamera(source, stall_periods=5)  # 100 ms without a frame is a stall
    got = Collector()
    cam.start(got)
    try:
        wait_for(lambda: len(got) >= 5, what="first frames")
        source.inject_stall(0.6)
        wait_for(lambda: cam.health().state == "degraded", what="stall reported")
        h = cam.health()
        assert h.extra["stalls"] == 1 and "no frame for" in h.message
        n = len(got)
        wait_for(lambda: cam.health().state == "running" and len(got) > n + 5, what="recovery")
    finally:
        cam.stop()
    h = cam.health()
    assert h.extra["stalls"] == 1 and h.reconnects == 0
    assert h.dropped == lost(source)  # a stall loses no counted frames: the counter held
    assert sum(e.fault == "after_stall" for e in source.log) == 1
    stalled = next(s for s, e in zip(got.samples, (e for e in source.log if e.delivered),
                                     strict=False) if e.fault == "after_stall")  # fmt: skip
    before = got.samples[got.samples.index(stalled) - 1]
    assert stalled.device_time_ns - before.device_time_ns >= 0.6e9


def test_a_source_that_stops_is_reopened_and_failures_are_reported(scene_video) -> None:
    path, _ = scene_video
    source = VideoFileSource(path)
    cam = FisheyeCamera(source, reopen_after_s=0.3)
    got = Collector()
    cam.start(got)
    hidden = path.with_suffix(".away")
    try:
        wait_for(lambda: len(got) >= 5, what="first frames")
        path.rename(hidden)  # reopening must fail until the file is back
        source.inject_stall(30.0)
        wait_for(lambda: cam.health().extra["reopen_failures"] >= 1, what="a failed reopen")
        h = cam.health()
        assert h.state == "reconnecting" and "no such file" in h.message
        hidden.rename(path)
        n = len(got)
        wait_for(lambda: len(got) > n + 5, what="frames after reopening")
    finally:
        cam.stop()
    h = cam.health()
    assert h.reconnects == 1 and h.extra["stalls"] == 1
    seqs = [s.seq for s in got.samples]
    assert seqs == sorted(set(seqs))


def test_truncated_jpegs_are_counted_and_kept_as_sent() -> None:
    source = RenderedSource(Scene(), fps=50, **SMALL)
    cam = FisheyeCamera(source)
    got = Collector()
    cam.start(got)
    try:
        wait_for(lambda: len(got) >= 3, what="first frames")
        source.inject_truncation(3, keep=0.4)
        wait_for(lambda: cam.health().extra["bad_jpeg"] == 3, what="three bad JPEGs")
        wait_for(lambda: len(got) >= 12, what="more frames")
    finally:
        cam.stop()
    bad = [s for s in got.samples if jpeg_problem(s.payload.jpeg)]
    assert len(bad) == 3 and cam.health().extra["bad_jpeg"] == 3
    assert "truncated JPEG" in cam.health().message
    for s in bad:
        full = source.render_jpeg(s.seq / source.fps)
        assert full.startswith(s.payload.jpeg) and len(s.payload.jpeg) == int(len(full) * 0.4)


@pytest.mark.parametrize("clock", ["epoch", "none"])
def test_capture_times_off_the_host_clock_fall_back_to_arrival(clock: str) -> None:
    source = RenderedSource(Scene(), fps=50, timestamps=clock, **SMALL)
    cam = FisheyeCamera(source)
    got = Collector()
    cam.start(got)
    try:
        wait_for(lambda: len(got) >= 5, what="frames")
    finally:
        cam.stop()
    assert all(s.device_time_ns is None for s in got.samples)
    assert cam.health().extra["timestamp_source"] == "arrival"


def test_a_failing_sink_is_counted_and_capture_goes_on() -> None:
    source = RenderedSource(Scene(), fps=50, **SMALL)
    cam = FisheyeCamera(source)
    got = Collector()

    def sink(s: Sample) -> None:
        got(s)
        if s.seq == 2:
            raise ValueError("consumer bug")

    cam.start(sink)
    try:
        wait_for(lambda: len(got) >= 6, what="frames after the sink error")
    finally:
        cam.stop()
    assert cam.health().extra["sink_errors"] == 1


def _grasp_t(scene: Scene) -> float:
    """A time in the first cycle when the hand holds the cup."""
    return next(t for t in np.arange(0.0, 8.0, 0.1) if scene.carrying(t))


def _hue_mask(img: np.ndarray, bgr: tuple[int, int, int]) -> np.ndarray:
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV).astype(int)
    ref = cv2.cvtColor(np.uint8([[bgr]]), cv2.COLOR_BGR2HSV)[0, 0].astype(int)
    return (abs(hsv[..., 0] - ref[0]) <= 8) & (hsv[..., 1] > 100) & (hsv[..., 2] > 80)


def test_rendered_frames_show_hand_and_cup_during_the_grasp() -> None:
    scene = Scene()
    source = RenderedSource(scene)
    t = _grasp_t(scene)
    img = cv2.imdecode(np.frombuffer(source.render_jpeg(t), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (480, 640, 3)
    glove = _hue_mask(img, GLOVE_BGR).mean()
    cup = _hue_mask(img, (40, 40, 190)).mean()
    assert glove > 0.02 and cup > 0.02, (glove, cup)
    assert img[0, 0].max() < 10 and img[-1, -1].max() < 10  # corners: outside the lens circle


def test_rendering_is_deterministic_for_a_seed_and_time() -> None:
    a = RenderedSource(Scene(SceneConfig(seed=3)), **SMALL)
    b = RenderedSource(Scene(SceneConfig(seed=3)), **SMALL)
    c = RenderedSource(Scene(SceneConfig(seed=4)), **SMALL)
    assert a.render_jpeg(2.2) == b.render_jpeg(2.2)
    assert a.render_jpeg(2.2) != c.render_jpeg(2.2)
    assert a.render_jpeg(2.2) != a.render_jpeg(4.0)


def test_render_and_encode_cost_well_under_a_frame_period() -> None:
    source = RenderedSource(Scene())  # 640x480, as on the rig
    source.render_jpeg(0.0)
    cpu0 = time.thread_time()
    for i in range(15):
        source.render_jpeg(i / 30)
    per_frame = (time.thread_time() - cpu0) / 15
    assert per_frame < 0.4 / 30, f"{per_frame * 1e3:.1f} ms CPU per 640x480 frame"


def _absent_index() -> int:
    return next(n for n in range(9, 64) if not os.path.exists(f"/dev/video{n}"))


def test_missing_camera_is_a_one_line_device_error(tmp_path: Path) -> None:
    n = _absent_index()
    with pytest.raises(DeviceError) as err:
        FisheyeCamera.from_config(CameraConfig(device=n)).start(lambda s: None)
    text = str(err.value)
    assert "\n" not in text and f"/dev/video{n}" in text and "no such device" in text
    with pytest.raises(DeviceError, match="not a video device node"):
        V4L2Source(str(tmp_path)).open()


def test_a_node_that_is_not_a_camera_is_refused_by_the_v4l2_backend() -> None:
    with pytest.raises(DeviceError, match="V4L2 backend cannot open it"):
        V4L2Source("/dev/null").open()


def test_missing_video_file_is_a_device_error(tmp_path: Path) -> None:
    with pytest.raises(DeviceError, match="no such file"):
        FisheyeCamera(VideoFileSource(tmp_path / "none.avi")).start(lambda s: None)


def test_a_camera_mode_other_than_asked_names_each_wrong_setting() -> None:
    assert mode_error("/dev/video0", (1280, 800, 60.0), "MJPG", (1280, 800, 60.0)) is None
    err = mode_error("/dev/video0", (1280, 800, 60.0), "YUYV", (640, 480, 30.0))
    assert str(err) == (
        "camera /dev/video0: asked for 1280x800 MJPG at 60 fps, device gives 640x480 YUYV at "
        "30 fps (fourcc, size, fps); choose a mode from "
        "`v4l2-ctl -d /dev/video0 --list-formats-ext`"
    )


def test_a_file_that_does_not_loop_ends_without_more_frames(scene_video) -> None:
    path, written = scene_video
    source = VideoFileSource(path, fps=200, loop=False, buffers=0)  # no queue overruns
    source.open()
    try:
        frames = [source.read() for _ in range(len(written) + 2)]
    finally:
        source.close()
    assert [f.jpeg for f in frames[: len(written)]] == written
    assert frames[len(written) :] == [None, None]
