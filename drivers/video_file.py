"""A video file played as a camera behind `FrameSource`, on a free-running sensor's schedule.

Frame k is captured at open + k / fps (host monotonic ns, reported as the capture buffer
timestamp), a reader that falls more than `buffers` frames behind loses frames as a full V4L2
queue would, and faults can be injected (stall, truncated JPEG, dropped frames). Every frame,
delivered or lost, goes into `log`, so a test can compare what the driver saw with what was
sent. `PacedSource` is the schedule; `VideoFileSource` (a rig file's `[camera] source =
"file.avi"`) and the simulated rig's renderer make the JPEGs.
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import cv2

from uvta.drivers.base import DeviceError, monotonic_ns
from uvta.drivers.camera import FrameSource, RawFrame, fourcc_string

_NS = 1_000_000_000
TIMESTAMP_CLOCKS = ("monotonic", "epoch", "none")


@dataclass(frozen=True, slots=True)
class FrameLog:
    """What the emulator did with frame `counter`."""

    counter: int
    capture_ns: int  # scheduled capture time, host monotonic ns
    nbytes: int  # bytes delivered (0 when not delivered)
    sha1: str  # of the delivered bytes ("" when not delivered)
    fault: str  # "" | "truncated" | "after_stall" | "dropped" | "overrun"
    delivered: bool


class PacedSource(FrameSource):
    """A FrameSource on a fixed frame schedule with injectable faults; subclasses make JPEGs.

    `report_counter=False` hides the frame counter (like OpenCV's V4L2 backend), so the
    driver must find drops from timestamp gaps. `timestamps` is the clock the capture
    timestamp is on: "monotonic" (as uvcvideo), "epoch" (a wrong clock) or "none".
    """

    def __init__(
        self,
        fps: float,
        report_counter: bool = True,
        timestamps: str = "monotonic",
        buffers: int = 4,
        read_timeout: float = 0.1,
        log_size: int = 100_000,
    ) -> None:
        if timestamps not in TIMESTAMP_CLOCKS:
            raise ValueError(f"timestamps={timestamps!r}; expected one of {TIMESTAMP_CLOCKS}")
        self.fps = fps
        self.report_counter = report_counter
        self.timestamps = timestamps
        self.buffers = buffers
        self.read_timeout = read_timeout
        self.log: deque[FrameLog] = deque(maxlen=log_size)
        self.width = self.height = 0
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._open = False
        self._ended = False
        self._counter = 0  # next frame's counter; it survives close/open like a device's
        self._anchor_ns = 0
        self._k = 0  # frames since the anchor
        self._epoch_offset = 0
        self._drop_pending = 0
        self._truncate_pending: list[float] = []
        self._after_stall = False

    # -- subclass hooks ----------------------------------------------------------------------

    def _open_media(self) -> None:
        """Open the underlying media and set width, height and fps."""

    def _close_media(self) -> None:
        """Release the underlying media."""

    def _produce(self, counter: int, capture_ns: int, deliver: bool) -> bytes | None:
        """JPEG bytes of the frame captured at `capture_ns` (may be b"" when not delivered);
        None at the end."""
        raise NotImplementedError

    # -- FrameSource -------------------------------------------------------------------------

    def open(self) -> None:
        self._open_media()
        with self._lock:
            self._anchor_ns, self._k = monotonic_ns(), 0
            self._epoch_offset = time.time_ns() - monotonic_ns()
            self._ended = False
            self._open = True
        self._wake.clear()

    def close(self) -> None:
        with self._lock:
            was_open, self._open = self._open, False
        self._wake.set()
        if was_open:
            self._close_media()

    def read(self) -> RawFrame | None:
        deadline = monotonic_ns() + int(self.read_timeout * _NS)
        while True:
            now = monotonic_ns()
            with self._lock:
                if not self._open:
                    return None
                due = deadline if self._ended else self._due_ns()
                if now >= due and not self._ended:
                    frame = self._emit(now)
                    if frame is not None:
                        return frame
                    continue  # that frame was lost: wait for the next one
            if now >= deadline:
                return None
            self._wake.wait((min(due, deadline) - now) / _NS)

    # -- faults ------------------------------------------------------------------------------

    def inject_stall(self, seconds: float) -> None:
        """Deliver nothing for `seconds` from now (the frame counter does not advance)."""
        with self._lock:
            self._anchor_ns = max(self._due_ns(), monotonic_ns()) + int(seconds * _NS)
            self._k = 0
            self._after_stall = True

    def inject_truncation(self, count: int = 1, keep: float = 0.5) -> None:
        """Cut each of the next `count` delivered JPEGs to the first `keep` of their bytes."""
        with self._lock:
            self._truncate_pending.extend([keep] * count)

    def inject_drop(self, count: int) -> None:
        """Lose the next `count` frames: their counters and capture times pass unsent."""
        with self._lock:
            self._drop_pending += count

    # -- internals (under the lock) ----------------------------------------------------------

    def _due_ns(self) -> int:
        return self._anchor_ns + round(self._k * _NS / self.fps)

    def _emit(self, now: int) -> RawFrame | None:
        counter, capture = self._counter, self._due_ns()
        self._counter += 1
        self._k += 1
        lost = ""
        if self.buffers and now - capture > self.buffers * _NS / self.fps:
            lost = "overrun"  # the reader is too late: the device's queue overflowed
        elif self._drop_pending:
            self._drop_pending -= 1
            lost = "dropped"
        jpeg = self._produce(counter, capture, deliver=not lost)
        if jpeg is None:  # end of a non-looping file
            self._counter -= 1
            self._ended = True
            return None
        if lost:
            self.log.append(FrameLog(counter, capture, 0, "", lost, False))
            return None
        fault = ""
        if self._truncate_pending:
            jpeg = jpeg[: max(2, int(len(jpeg) * self._truncate_pending.pop(0)))]
            fault = "truncated"
        elif self._after_stall:
            fault = "after_stall"
        self._after_stall = False
        self.log.append(
            FrameLog(counter, capture, len(jpeg), hashlib.sha1(jpeg).hexdigest(), fault, True)
        )
        ts = {"monotonic": capture, "epoch": capture + self._epoch_offset, "none": None}
        return RawFrame(jpeg, self.width, self.height, ts[self.timestamps],
                        counter if self.report_counter else None)  # fmt: skip


class VideoFileSource(PacedSource):
    """Frames of a video file through OpenCV's FFmpeg backend, in real time at its fps.

    For MJPG files the demuxed packets (the stored JPEGs) pass through byte for byte
    (`CAP_PROP_FORMAT = -1`); other codecs are decoded and JPEG-encoded, as a camera's
    encoder would.
    """

    def __init__(
        self, path: str | Path, fps: float | None = None, loop: bool = True,
        quality: int = 90, **paced: object,
    ) -> None:  # fmt: skip
        super().__init__(fps or 30.0, **paced)  # type: ignore[arg-type]
        self.path = Path(path)
        self.loop = loop
        self.quality = quality
        self._fps_given = fps
        self._cap: cv2.VideoCapture | None = None
        self.raw = False  # whether packets pass through undecoded (known after open)

    def describe(self) -> str:
        return f"video file {self.path}"

    def _open_media(self) -> None:
        if not self.path.is_file():
            raise DeviceError(
                self.describe(), "path", "no such file",
                "give the path of an existing video (an MJPG .avi keeps the bytes exact)",
            )  # fmt: skip
        self._cap = self._capture()
        file_fps = self._cap.get(cv2.CAP_PROP_FPS)
        if not self._fps_given and file_fps <= 0:
            raise DeviceError(self.describe(), "fps", "the file states no frame rate",
                              "pass fps= to VideoFileSource")  # fmt: skip
        self.fps = self._fps_given or file_fps
        self.width = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        self.height = int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))

    def _capture(self) -> cv2.VideoCapture:
        cap = cv2.VideoCapture(str(self.path), cv2.CAP_FFMPEG)
        if not cap.isOpened():
            raise DeviceError(self.describe(), "path", "OpenCV cannot read it as video",
                              "give a video file FFmpeg reads (MJPG .avi, mp4, ...)")  # fmt: skip
        self.raw = fourcc_string(cap.get(cv2.CAP_PROP_FOURCC)) == "MJPG" and cap.set(
            cv2.CAP_PROP_FORMAT, -1
        )
        return cap

    def _close_media(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _produce(self, counter: int, capture_ns: int, deliver: bool) -> bytes | None:
        if self._cap is None:
            return None
        ok = self._cap.grab()
        if not ok and self.loop:  # rewind by reopening: seeking in raw mode is not reliable
            self._cap.release()
            self._cap = self._capture()
            ok = self._cap.grab()
        if not ok:
            return None
        if not deliver:
            return b""
        ok, buf = self._cap.retrieve()
        if not ok:
            return None
        if self.raw:
            return buf.tobytes()
        return cv2.imencode(".jpg", buf, [cv2.IMWRITE_JPEG_QUALITY, self.quality])[1].tobytes()
