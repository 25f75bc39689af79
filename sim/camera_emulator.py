"""The simulated wrist camera: the scripted scene through a synthetic fisheye, as JPEGs on the
schedule of `uvta.drivers.video_file.PacedSource` (a free-running sensor with a V4L2 queue and
injectable faults), and a writer of MJPG videos whose stored bytes a test knows.

`RenderedSource` renders in the calling interpreter (tests, offline tools). The simulated rig
uses `RenderProcessSource`: a real camera encodes on its own silicon, so the emulated one
renders in its own process (`python -m uvta.sim.camera_emulator`, like the slcan adapter)
and the recorder's interpreter only receives the JPEG bytes, on the same schedule and with
the same buffer timestamps the driver sees from `RenderedSource`.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import select
import signal
import struct
import subprocess
import sys
from collections import deque
from collections.abc import Iterable
from pathlib import Path
from typing import BinaryIO

import cv2
import numpy as np

from uvta.drivers.video_file import PacedSource
from uvta.sim.fisheye_render import FisheyeIntrinsics, FisheyeRenderer
from uvta.sim.scene import Scene, SceneConfig

_NS = 1_000_000_000


class RenderedSource(PacedSource):
    """The scripted scene seen by a synthetic fisheye camera, JPEG-encoded per frame.

    Frame k shows scene time `start_t + k / fps`, so a seed and a frame counter give the
    same bytes every run; with `scene_t0_ns` (host monotonic ns of scene time 0, shared with
    the other emulators) a frame shows the scene at its capture time instead.
    """

    def __init__(
        self,
        scene: Scene,
        width: int = 640,
        height: int = 480,
        fps: float = 30.0,
        intrinsics: FisheyeIntrinsics | None = None,
        start_t: float = 0.0,
        quality: int = 90,
        scene_t0_ns: int | None = None,
        fixed_pose: np.ndarray | None = None,
        **paced: object,
    ) -> None:
        super().__init__(fps, **paced)  # type: ignore[arg-type]
        self.intrinsics = intrinsics or FisheyeIntrinsics.default(width, height)
        self.renderer = FisheyeRenderer(scene, self.intrinsics, fixed_pose)
        self.width, self.height = self.intrinsics.width, self.intrinsics.height
        self.start_t = start_t
        self.quality = quality
        self.scene_t0_ns = scene_t0_ns

    def describe(self) -> str:
        return f"rendered fisheye {self.width}x{self.height} at {self.fps:g} fps"

    def render_jpeg(self, t: float) -> bytes:
        """The JPEG the camera sends for scene time t (deterministic)."""
        img = self.renderer.render(t)
        return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])[1].tobytes()

    def _produce(self, counter: int, capture_ns: int, deliver: bool) -> bytes | None:
        if not deliver:
            return b""
        if self.scene_t0_ns is not None:  # one scene clock shared with the other emulators
            return self.render_jpeg((capture_ns - self.scene_t0_ns) / _NS)
        return self.render_jpeg(self.start_t + counter / self.fps)


# A request: the scene time to render and the oldest scene time still wanted (s); a reply:
# the JPEG's length, then its bytes (none for a frame older than that: lost meanwhile).
_REQUEST = struct.Struct("<dd")
_REPLY = struct.Struct("<I")
_READY = b"ready\n"


class RenderProcessSource(PacedSource):
    """`RenderedSource`'s frames, rendered and encoded in a child process.

    The schedule (and its faults and log) stays here; the child gets one request per frame
    (the scene time) and answers with the JPEG. The next frames' scene times are known as soon
    as a frame is taken, so they are asked for at once: the child renders while the grab
    thread waits for the capture time, and a frame is ready when it is due. Ctrl-C reaches
    the child with the terminal's process group: it ignores SIGINT and ends when this side
    closes its stdin.
    """

    AHEAD = 3  # frames asked for ahead: 100 ms of renderer starvation at 30 fps goes unseen

    def __init__(
        self,
        scene: SceneConfig,
        width: int = 640,
        height: int = 480,
        fps: float = 30.0,
        start_t: float = 0.0,
        quality: int = 90,
        scene_t0_ns: int | None = None,
        **paced: object,
    ) -> None:
        super().__init__(fps, **paced)  # type: ignore[arg-type]
        self.scene_config = scene
        self.width, self.height = width, height
        self.start_t = start_t
        self.quality = quality
        self.scene_t0_ns = scene_t0_ns
        self._proc: subprocess.Popen[bytes] | None = None
        self._asked: deque[float] = deque()  # scene times requested, in order

    def describe(self) -> str:
        return f"rendered fisheye {self.width}x{self.height} at {self.fps:g} fps (own process)"

    @property
    def pid(self) -> int | None:
        """The renderer's process id while it runs."""
        return self._proc.pid if self._proc is not None else None

    def _open_media(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            return  # a reopen (after a stall): the renderer is still there
        self.stop()  # a renderer that died: start a new one
        root = str(Path(__file__).resolve().parents[1])
        env = {
            **os.environ,
            "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]),
        }
        config = json.dumps(dataclasses.asdict(self.scene_config))
        cmd = [sys.executable, "-m", "uvta.sim.camera_emulator", "--scene", config,
               "--size", f"{self.width}x{self.height}", "--quality", str(self.quality)]  # fmt: skip
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        self._asked.clear()
        # The schedule starts when this returns: wait until the child can render at once.
        if self._proc.stdout.read(len(_READY)) != _READY:  # type: ignore[union-attr]
            self.stop()
            raise RuntimeError("the camera renderer process did not start")

    def _close_media(self) -> None:
        """Kept running across close/open (a reopen after a stall); `stop()` ends it."""

    def stop(self) -> None:
        """End the renderer process; safe twice."""
        self.close()
        proc, self._proc = self._proc, None
        if proc is None:
            return
        with contextlib.suppress(OSError):
            proc.stdin.close()  # type: ignore[union-attr]
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()  # type: ignore[union-attr]

    def _scene_t(self, counter: int, capture_ns: int) -> float:
        if self.scene_t0_ns is not None:  # one scene clock shared with the other emulators
            return (capture_ns - self.scene_t0_ns) / _NS
        return self.start_t + counter / self.fps

    def _ask(self, t: float, oldest: float) -> None:
        assert self._proc is not None and self._proc.stdin is not None
        self._proc.stdin.write(_REQUEST.pack(t, oldest))
        self._proc.stdin.flush()
        self._asked.append(t)

    def _answer(self) -> bytes:
        assert self._proc is not None and self._proc.stdout is not None
        self._asked.popleft()
        head = _read_exactly(self._proc.stdout, _REPLY.size)
        return _read_exactly(self._proc.stdout, _REPLY.unpack(head)[0])

    def _ask_ahead(self, counter: int) -> None:
        """Ask for the frames due after `counter` (`_emit` has advanced the schedule to the
        next one), so that a child that was briefly starved of CPU has frames in hand."""
        oldest = self._scene_t(counter + 1, self._due_ns())
        for i in range(self.AHEAD):
            due = self._anchor_ns + round((self._k + i) * _NS / self.fps)
            t = self._scene_t(counter + 1 + i, due)
            if t not in self._asked:
                self._ask(t, oldest)

    def _produce(self, counter: int, capture_ns: int, deliver: bool) -> bytes | None:
        if self._proc is None:
            return None
        if not deliver:  # a lost frame is never rendered; one asked for ahead is skipped
            return b""
        t = self._scene_t(counter, capture_ns)
        try:
            if t not in self._asked:  # frames before it were lost: the child skips those
                self._ask(t, t)
            while True:
                asked, jpeg = self._asked[0], self._answer()
                if asked == t:
                    break
            self._ask_ahead(counter)
        except (OSError, EOFError) as e:
            raise RuntimeError(f"the camera renderer process failed: {e}") from e
        return jpeg


def _read_exactly(f: BinaryIO, n: int) -> bytes:
    data = f.read(n)
    if data is None or len(data) != n:
        raise EOFError("the camera renderer process ended")
    return data


def _serve(source: RenderedSource, requests: int, replies: BinaryIO) -> None:
    """The child's loop: scene times in, their JPEGs out, until stdin closes. Every request
    waiting is read before each render, so that frames lost meanwhile (the recorder fell
    behind) are answered at once, empty, instead of rendered for nobody."""
    source.render_jpeg(0.0)  # first-call costs (allocation, tables) before the schedule starts
    replies.write(_READY)
    replies.flush()
    buf, queue, oldest, ended = b"", deque[float](), float("-inf"), False
    while queue or not ended:
        while not ended and (not queue or select.select([requests], [], [], 0)[0]):
            data = os.read(requests, 65536)
            ended = not data
            buf += data
            while len(buf) >= _REQUEST.size:
                t, floor = _REQUEST.unpack_from(buf)
                buf = buf[_REQUEST.size :]
                queue.append(t)
                oldest = floor  # the newest word (a reopened schedule may go back)
        if not queue:
            break
        t = queue.popleft()
        jpeg = source.render_jpeg(t) if t >= oldest else b""
        replies.write(_REPLY.pack(len(jpeg)) + jpeg)
        replies.flush()


def main(argv: list[str] | None = None) -> None:
    """Entry of the renderer process: scene times on stdin, length-prefixed JPEGs on stdout."""
    # Ctrl-C goes to the terminal's whole process group: the parent stops us, not the key.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    p = argparse.ArgumentParser(description="Render the simulated wrist camera's JPEGs.")
    p.add_argument("--scene", required=True, help="SceneConfig as JSON")
    p.add_argument("--size", default="640x480", help="WIDTHxHEIGHT")
    p.add_argument("--quality", type=int, default=90, help="JPEG quality")
    a = p.parse_args(argv)
    width, height = (int(v) for v in a.size.split("x"))
    source = RenderedSource(Scene(SceneConfig(**json.loads(a.scene))), width, height,
                            quality=a.quality)  # fmt: skip
    with contextlib.suppress(BrokenPipeError):  # the recorder went away
        _serve(source, sys.stdin.fileno(), sys.stdout.buffer)


def write_mjpg_video(
    path: str | Path, frames: Iterable[np.ndarray | bytes], fps: float, quality: int = 90
) -> list[bytes]:
    """Write an MJPG .avi whose stored frames are exactly the returned JPEG bytes.

    `frames` are BGR images (JPEG-encoded here) or JPEG bytes; either way the JPEGs go into
    the file as they are (FFmpeg writer in raw mode), so a test knows every stored byte.
    """
    jpegs = [
        f if isinstance(f, bytes)
        else cv2.imencode(".jpg", f, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()
        for f in frames
    ]  # fmt: skip
    if not jpegs:
        raise ValueError("write_mjpg_video needs at least one frame")
    first = cv2.imdecode(np.frombuffer(jpegs[0], np.uint8), cv2.IMREAD_COLOR)
    if first is None:
        raise ValueError("the first frame is not a decodable JPEG")
    size = (first.shape[1], first.shape[0])
    writer = cv2.VideoWriter(
        str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"MJPG"), fps, size,
        [cv2.VIDEOWRITER_PROP_RAW_VIDEO, 1],
    )  # fmt: skip
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write an MJPG video to {path}")
    try:
        for j in jpegs:
            writer.write(np.frombuffer(j, np.uint8).reshape(1, -1))
    finally:
        writer.release()
    return jpegs


def prerender_loop(path: Path, seconds: float, width: int, height: int, fps: int) -> int:
    """Write `seconds` of the rendered scene as an MJPG .avi; returns the frame count."""
    source = RenderedSource(Scene(SceneConfig()), width, height, fps)
    n = max(1, round(seconds * fps))
    write_mjpg_video(path, (source.render_jpeg(k / fps) for k in range(n)), fps)
    return n


if __name__ == "__main__":
    main()
