"""Wrist fisheye camera: V4L2 MJPG capture through OpenCV, the camera's JPEG bytes untouched.

`FisheyeCamera` runs one grab thread over any `FrameSource`: the real `V4L2Source` here, or
the emulated sources in `uvta.sim.camera_emulator`. Everything past `read()` (capture
timestamps, dropped-frame and stall detection, JPEG checks, reopening) is shared, so the
tests exercise the same code the rig runs.

Bad JPEGs: a frame whose bytes lack the SOI or EOI marker (a truncated USB transfer) is still
delivered as received, because the archive keeps raw device data; it is counted in
`health.extra["bad_jpeg"]` and named in `health.message`, never passed on silently.
"""

from __future__ import annotations

import abc
import logging
import os
import stat
from collections.abc import Callable
from dataclasses import dataclass

import cv2

from uvta.drivers.base import (
    CameraFrame,
    Device,
    DeviceError,
    Health,
    Sample,
    SampleSink,
    monotonic_ns,
)

log = logging.getLogger(__name__)

# V4L2_CID_EXPOSURE_AUTO menu values, which OpenCV passes through unchanged for
# CAP_PROP_AUTO_EXPOSURE unless OPENCV_VIDEOIO_V4L_RANGE_NORMALIZED=1 (then 0.25 = manual).
V4L2_EXPOSURE_AUTO = 0
V4L2_EXPOSURE_MANUAL = 1
V4L2_EXPOSURE_APERTURE_PRIORITY = 3
_NS = 1_000_000_000
# A capture timestamp this far from the arrival time is not on the host's CLOCK_MONOTONIC.
_MAX_CAPTURE_AGE_NS = _NS
_MAX_CAPTURE_AHEAD_NS = 2_000_000


@dataclass(frozen=True, slots=True)
class RawFrame:
    """One frame as the source delivered it: the JPEG bytes and what the source knows."""

    jpeg: bytes
    width: int
    height: int
    capture_ns: int | None  # host monotonic ns of the capture buffer; None when unknown
    counter: int | None = None  # the source's own frame counter; None when it has none


class FrameSource(abc.ABC):
    """Where frames come from: a V4L2 device, a video file or a renderer."""

    #: frames per second the source announces (known after `open()`), None if unknown
    fps: float | None = None

    @abc.abstractmethod
    def open(self) -> None:
        """Acquire the source; raise DeviceError for a user mistake."""

    @abc.abstractmethod
    def read(self) -> RawFrame | None:
        """The next frame, or None when none came (timeout, failure or closed)."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the source; safe to call twice."""

    @abc.abstractmethod
    def describe(self) -> str:
        """A short name for messages, e.g. "camera /dev/video0"."""


def jpeg_problem(data: bytes) -> str:
    """Why `data` is not a complete JPEG, or "" when it looks whole (markers only, no decode)."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        return "no SOI marker (not a JPEG)"
    # UVC cameras may pad the buffer with zeros after EOI.
    if not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        return "no EOI marker (truncated JPEG)"
    return ""


def fourcc_string(code: float) -> str:
    """The four characters of an OpenCV FOURCC property value."""
    c = int(code)
    return "".join(chr((c >> (8 * i)) & 0xFF) for i in range(4)).strip("\x00") or "none"


def mode_error(
    path: str, asked: tuple[int, int, float], fourcc: str, got: tuple[int, int, float]
) -> DeviceError | None:
    """The error for camera `path` giving a mode (fourcc, w, h, fps) unlike the MJPG asked."""
    (w, h, fps), (gw, gh, gfps) = asked, got
    bad = [
        name
        for name, wrong in (
            ("fourcc", fourcc != "MJPG"),
            ("size", (gw, gh) != (w, h)),
            ("fps", abs(gfps - fps) > 0.5),
        )
        if wrong
    ]
    if not bad:
        return None
    return DeviceError(
        f"camera {path}", ", ".join(bad),
        f"asked for {w}x{h} MJPG at {fps:g} fps, device gives {gw}x{gh} {fourcc} at {gfps:g} fps",
        f"choose a mode from `v4l2-ctl -d {path} --list-formats-ext`",
    )  # fmt: skip


def _device_path(device: int | str) -> str:
    return f"/dev/video{device}" if isinstance(device, int) else str(device)


class V4L2Source(FrameSource):
    """A UVC/V4L2 camera through OpenCV's V4L2 backend, MJPG at a fixed mode and exposure.

    `CAP_PROP_CONVERT_RGB = 0` makes `read()` return the driver's MJPG buffer (the camera's
    own JPEG, copied out of the mmap buffer, never decoded). `CAP_PROP_POS_MSEC` is the V4L2
    buffer timestamp (`1000 * tv_sec + tv_usec / 1000`, 0 before the first frame), which
    uvcvideo takes from CLOCK_MONOTONIC, the clock of `time.monotonic_ns()`. The backend
    exposes no frame sequence number, so drops are found from timestamp gaps. Fixed exposure
    is `CAP_PROP_AUTO_EXPOSURE = 1` (V4L2_CID_EXPOSURE_AUTO = V4L2_EXPOSURE_MANUAL) then
    `CAP_PROP_EXPOSURE = exposure` (V4L2_CID_EXPOSURE_ABSOLUTE, 100 us units); None leaves
    the camera's auto exposure. `buffers` is the V4L2 capture queue (`CAP_PROP_BUFFERSIZE`,
    OpenCV's default 4): the camera drops frames once the grab thread is that many frames
    late, so 8 at 60 fps rides out a 130 ms host stall.
    """

    def __init__(
        self,
        device: int | str = 0,
        width: int = 1280,
        height: int = 800,
        fps: float = 60.0,
        exposure: int | None = 50,
        buffers: int = 8,
    ) -> None:
        self.path = _device_path(device)
        self.width, self.height, self.fps, self.exposure = width, height, fps, exposure
        self.buffers = buffers
        self._cap: cv2.VideoCapture | None = None

    def describe(self) -> str:
        return f"camera {self.path}"

    def open(self) -> None:
        self._check_node()
        cap = cv2.VideoCapture(self.path, cv2.CAP_V4L2)
        if not cap.isOpened():
            raise DeviceError(
                self.describe(), "device", "OpenCV's V4L2 backend cannot open it",
                f"check it is a capture node (`v4l2-ctl -d {self.path} --all`) and that no "
                f"other program holds it (`fuser {self.path}`)",
            )  # fmt: skip
        try:
            self._configure(cap)
        except DeviceError:
            cap.release()
            raise
        self._cap = cap

    def _check_node(self) -> None:
        try:
            mode = os.stat(self.path).st_mode
        except FileNotFoundError:
            raise DeviceError(
                self.describe(), "device", "no such device",
                "plug the camera in, or pick an existing node from `v4l2-ctl --list-devices`",
            ) from None  # fmt: skip
        if not stat.S_ISCHR(mode):
            raise DeviceError(
                self.describe(), "device", "not a video device node",
                "give a /dev/videoN path or its index from `v4l2-ctl --list-devices`",
            )  # fmt: skip
        if not os.access(self.path, os.R_OK | os.W_OK):
            raise DeviceError(
                self.describe(), "device", "permission denied",
                "add the user to the 'video' group (`sudo usermod -aG video $USER`, then log "
                "in again)",
            )  # fmt: skip

    def _configure(self, cap: cv2.VideoCapture) -> None:
        # The queue first, then FOURCC: each change restarts the stream with what is set.
        if not cap.set(cv2.CAP_PROP_BUFFERSIZE, self.buffers):
            log.warning("%s: the driver refused %d capture buffers", self.describe(), self.buffers)
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"MJPG"))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        cap.set(cv2.CAP_PROP_FPS, self.fps)
        err = mode_error(
            self.path, (self.width, self.height, self.fps),
            fourcc_string(cap.get(cv2.CAP_PROP_FOURCC)),
            (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
             cap.get(cv2.CAP_PROP_FPS)),
        )  # fmt: skip
        if err is not None:
            raise err
        if self.exposure is not None:
            cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_EXPOSURE_MANUAL)
            cap.set(cv2.CAP_PROP_EXPOSURE, self.exposure)
            mode = cap.get(cv2.CAP_PROP_AUTO_EXPOSURE)
            value = cap.get(cv2.CAP_PROP_EXPOSURE)
            if mode != V4L2_EXPOSURE_MANUAL or value != self.exposure:
                raise DeviceError(
                    self.describe(), "exposure",
                    f"asked for manual exposure {self.exposure} (x100 us), device reports "
                    f"mode {mode:g} and exposure {value:g}",
                    f"pick a value in exposure_time_absolute's range (`v4l2-ctl -d {self.path} "
                    f"-l`) or exposure = none for auto exposure",
                )  # fmt: skip
        if not cap.set(cv2.CAP_PROP_CONVERT_RGB, 0):
            raise DeviceError(
                self.describe(), "convert_rgb", "the backend refuses raw MJPG buffers",
                "install an OpenCV build with the V4L2 backend (opencv-python-headless)",
            )  # fmt: skip

    def read(self) -> RawFrame | None:
        if self._cap is None:
            return None
        ok, buf = self._cap.read()  # blocks until the next buffer (OpenCV waits up to 10 s)
        if not ok or buf is None or buf.size == 0:
            return None
        msec = self._cap.get(cv2.CAP_PROP_POS_MSEC)
        capture_ns = round(msec * 1000.0) * 1000 if msec > 0 else None  # us resolution
        return RawFrame(buf.tobytes(), self.width, self.height, capture_ns, None)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


@dataclass
class CameraConfig:
    """The wrist camera's rig settings."""

    device: int | str = 0  # index, /dev/videoN, or a stable /dev/v4l/by-id/... link
    width: int = 1280
    height: int = 800
    fps: float = 60.0
    exposure: int | None = 50  # exposure_time_absolute, 100 us units; None = auto
    stream: str = "camera/wrist"


class FisheyeCamera(Device):
    """Grab thread over a FrameSource: one `Sample` with a `CameraFrame` per frame.

    `seq` is the source's frame counter (offset to stay monotonic across reopens) or, for a
    source without one, a count that also advances over frames found missing from capture
    timestamp gaps (a gap over 1.5 periods adds round(gap / period) - 1). `device_time_ns` is
    the capture buffer timestamp when it is plausible host monotonic time, else None
    (`health.extra["timestamp_source"]` says which). No frame for `stall_periods` periods
    makes the state "degraded"; none for `reopen_after_s` closes and reopens the source.
    """

    device_clock = "host"  # capture buffer stamps are host CLOCK_MONOTONIC ns already

    def __init__(
        self,
        source: FrameSource,
        stream: str = "camera/wrist",
        nominal_fps: float | None = None,
        stall_periods: float = 5.0,
        reopen_after_s: float = 2.0,
    ) -> None:
        super().__init__(stream)
        self.source = source
        self._nominal_fps = nominal_fps
        self._stall_periods = stall_periods
        self._reopen_after_ns = int(reopen_after_s * _NS)
        self._period_ns = _NS / (nominal_fps or 30.0)
        self._last_frame_ns = 0  # arrival of the last frame (or of the last open)
        self._stalled = False
        self._reset_anchors()
        self._last_seq = -1
        self._health.extra.update(
            bad_jpeg=0, stalls=0, reopen_failures=0, sink_errors=0, timestamp_source="none"
        )

    @classmethod
    def from_config(cls, config: CameraConfig) -> FisheyeCamera:
        """The V4L2 camera a rig config describes."""
        source = V4L2Source(config.device, config.width, config.height, config.fps,
                            config.exposure)  # fmt: skip
        return cls(source, config.stream, config.fps)

    # A V4L2 read can block for a frame period (10 s on a dead device); the grab loop closes
    # the source itself when it gets out.
    join_timeout_s = 12.0

    def _open(self, sink: SampleSink) -> list[tuple[str, Callable[[], None]]]:
        self.source.open()  # user mistakes raise DeviceError here, in the caller's thread
        fps = self._nominal_fps or self.source.fps or 30.0
        self._period_ns = _NS / fps
        self._last_frame_ns = monotonic_ns()
        self._note(state="running", message="")
        return [(f"grab {self.stream}", lambda: self._run(sink))]

    def health(self) -> Health:
        self._check_stall(monotonic_ns())  # a stall shows even while read() is blocked
        return super().health()

    # -- grab thread -------------------------------------------------------------------------

    def _run(self, sink: SampleSink) -> None:
        try:
            while not self._stop_event.is_set():
                called = monotonic_ns()
                try:
                    frame = self.source.read()
                except Exception as exc:  # runtime trouble shows in health, never raises
                    self._note(message=f"{self.source.describe()}: read failed: {exc}")
                    frame = None
                now = monotonic_ns()
                if frame is not None:
                    self._on_frame(frame, now, sink)
                    continue
                if now - called < 1_000_000:  # failing fast (unplugged): do not spin
                    self._stop_event.wait(min(self._period_ns / _NS, 0.05))
                self._on_miss(monotonic_ns())
        finally:
            self.source.close()

    def _reset_anchors(self) -> None:
        """Forget the last counter and timestamp (start, reopen): no drops across the gap."""
        self._last_counter: int | None = None
        self._counter_offset = 0
        self._last_ts: int | None = None  # last capture (or arrival) time used for gaps
        self._last_device_ts: int | None = None

    def _on_frame(self, frame: RawFrame, now: int, sink: SampleSink) -> None:
        ts = frame.capture_ns
        plausible = (
            ts is not None
            and now - _MAX_CAPTURE_AGE_NS <= ts <= now + _MAX_CAPTURE_AHEAD_NS
            and (self._last_device_ts is None or ts > self._last_device_ts)
        )
        device_ts = ts if plausible else None
        missing = 0
        if frame.counter is not None:
            if self._last_counter is None or frame.counter <= self._last_counter:
                # first frame, or the source restarted its count: continue our numbering
                self._counter_offset = self._last_seq + 1 - frame.counter
            else:
                missing = frame.counter - self._last_counter - 1
            self._last_counter = frame.counter
            seq = frame.counter + self._counter_offset
        else:
            t = device_ts if device_ts is not None else now
            if self._last_ts is not None and t - self._last_ts > 1.5 * self._period_ns:
                missing = round((t - self._last_ts) / self._period_ns) - 1
            self._last_ts = t
            seq = self._last_seq + 1 + missing
        self._last_seq = seq
        if device_ts is not None:
            self._last_device_ts = device_ts
        problem = jpeg_problem(frame.jpeg)
        with self._lock:
            h = self._health
            h.received += 1
            h.dropped += missing
            h.last_seen_ns = now
            h.extra["timestamp_source"] = "buffer" if device_ts is not None else "arrival"
            if self._stalled or h.state != "running":
                self._stalled = False
                h.state, h.message = "running", ""
            if problem:
                h.extra["bad_jpeg"] += 1  # type: ignore[operator]
                h.message = f"{self.source.describe()}: frame {seq}: {problem}; kept as sent"
            self._last_frame_ns = now
        sample = Sample(self.stream, seq, device_ts, now,
                        CameraFrame(frame.jpeg, frame.width, frame.height))  # fmt: skip
        try:
            sink(sample)
        except Exception as exc:  # the consumer's fault must not stop capture
            with self._lock:
                self._health.extra["sink_errors"] += 1  # type: ignore[operator]
                self._health.message = f"{self.stream}: sink raised {exc!r}"

    def _check_stall(self, now: int) -> None:
        with self._lock:
            h = self._health
            gap = now - self._last_frame_ns
            if h.state == "running" and not self._stalled and gap > self._stall_ns():
                self._stalled = True
                h.extra["stalls"] += 1  # type: ignore[operator]
                h.state = "degraded"
                h.message = (
                    f"{self.source.describe()}: no frame for {gap / _NS:.2f} s "
                    f"(one expected every {self._period_ns / 1e6:.1f} ms)"
                )

    def _stall_ns(self) -> float:
        return self._stall_periods * self._period_ns

    def _on_miss(self, now: int) -> None:
        self._check_stall(now)
        if now - self._last_frame_ns > self._reopen_after_ns:
            self._reopen(now)

    def _reopen(self, since: int) -> None:
        """Close and reopen the source until it opens or the driver stops."""
        desc = self.source.describe()
        gap_s = (since - self._last_frame_ns) / _NS
        self._note(state="reconnecting", message=f"{desc}: no frame for {gap_s:.1f} s, reopening")
        backoff = 0.2
        while not self._stop_event.is_set():
            self.source.close()
            try:
                self.source.open()
                break
            except Exception as exc:  # unplugged or busy: keep trying, say why
                with self._lock:
                    self._health.extra["reopen_failures"] += 1  # type: ignore[operator]
                    self._health.message = f"reopen failed: {exc}"
            self._stop_event.wait(backoff)
            backoff = min(backoff * 2.0, 5.0)
        else:
            return
        self._reset_anchors()
        with self._lock:
            self._health.reconnects += 1
            self._last_frame_ns = monotonic_ns()
            self._stalled = False
