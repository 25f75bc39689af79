"""The simulated wrist camera: the scripted scene through a synthetic fisheye, as JPEGs on the
schedule of `uvta.drivers.video_file.PacedSource` (a free-running sensor with a V4L2 queue and
injectable faults), and a writer of MJPG videos whose stored bytes a test knows.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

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
        **paced: object,
    ) -> None:
        super().__init__(fps, **paced)  # type: ignore[arg-type]
        self.intrinsics = intrinsics or FisheyeIntrinsics.default(width, height)
        self.renderer = FisheyeRenderer(scene, self.intrinsics)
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
