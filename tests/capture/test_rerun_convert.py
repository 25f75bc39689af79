"""Episode files decode in Rerun's own MCAP importer: images, poses and transforms."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from uvta.archive.writer import EpisodeWriter
from uvta.capture.messages import MessageBuilder
from uvta.drivers.base import CameraFrame, ExoReading, FsrReading, Sample, TrackerPose
from uvta.sim.camera_emulator import RenderedSource
from uvta.sim.scene import WRIST_T_CAMERA, WRIST_T_TRACKER, Scene, matrix_pose


def _episode(path: Path, seconds: float = 1.0) -> None:
    scene = Scene()
    cam = RenderedSource(scene, 320, 240, 10)
    builder = MessageBuilder(WRIST_T_TRACKER, WRIST_T_CAMERA)
    w = EpisodeWriter(path)
    w.add_metadata("uvta.session", {"task": "t"})
    t0 = 1_800_000_000_000_000_000
    samples: list[Sample] = []
    for k in range(int(seconds * 100)):
        t = k / 100
        ns = t0 + int(t * 1e9)
        counts = scene.fsr_counts(t)
        samples.append(Sample("fsr", k, ns, ns, FsrReading(counts)))
        q = scene.joints(t)
        samples.append(Sample("exo", k, ns, ns, ExoReading(q, np.zeros(22, np.uint16), 1)))
        for role in ("reference", "wrist"):
            p, quat = matrix_pose(scene.tracker_pose(role, t))
            pose = TrackerPose(role, f"LHR-{role}", p, quat)
            samples.append(Sample(f"tracker/{role}", k, ns, ns, pose))
        if k % 10 == 0:
            jpeg = cam.render_jpeg(t)
            samples.append(Sample("camera/wrist", k // 10, ns, ns, CameraFrame(jpeg, 320, 240)))
    for s in samples:
        for out in builder.build(s, s.device_time_ns):
            w.write(out.topic, out.message, s.host_arrival_ns, s.device_time_ns)
    w.close()


def test_rerun_mcap_convert_decodes_images_poses_and_transforms(tmp_path: Path) -> None:
    mcap = tmp_path / "ep.mcap"
    rrd = tmp_path / "ep.rrd"
    _episode(mcap)
    rerun = [sys.executable, "-m", "rerun"]
    subprocess.run(
        [*rerun, "mcap", "convert", str(mcap), "-o", str(rrd)],
        check=True,
        capture_output=True,
        timeout=120,
    )
    stats = subprocess.run(
        [*rerun, "rrd", "stats", str(rrd)], check=True, capture_output=True, text=True, timeout=120
    )
    text = stats.stdout + stats.stderr
    for entity in (
        "/camera/wrist/image",
        "/tactile/fsr",
        "/exo/encoders",
        "/tf",
        "/tracker/wrist/pose",
        "/tracker/reference/pose",
    ):
        assert re.search(rf"^{re.escape(entity)}: \d+", text, re.M), entity
    for component in (
        "EncodedImage:blob",
        "Transform3D:translation",
        "Transform3D:child_frame",
        "InstancePoses3D:translations",
        "uvta.FsrSample:message",
    ):
        assert component in text, component
