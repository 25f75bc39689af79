"""The simulated rig: every emulator on one scene clock, the real drivers against them.

Each emulator sits behind its real OS channel: the FSR board on a pty in its own process, the
exoskeleton behind an slcan adapter on a pty in its own process, the fisheye renderer in its
own process behind the camera's frame source, and the trackers in a child process like
libsurvive. The session it returns is capture's own `RigSession`, so the recorder cannot tell
it from hardware.
"""

from __future__ import annotations

import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from uvta.capture.rig import CameraSection
from uvta.capture.setup import RigSession
from uvta.drivers.base import Device
from uvta.rig_calibration import RigCalibration


@dataclass(frozen=True)
class SimOptions:
    """The simulated rig: rates and formats as the real one, every device emulated."""

    seed: int = 0
    fsr_rate_hz: int = 1000
    fsr_skew_ppm: float = 100.0  # the board's crystal runs fast
    fsr_seq_start: int = 0  # the board's first u16 seq (near 65535: it wraps soon after start)
    fsr_offset_us: int = 123_456  # the board's u32 us clock at start (near 2**32: it wraps)
    fsr_half_frame_at_start: bool = False  # the driver's first read starts mid-frame
    exo_rate_hz: int = 500
    exo_transport: str = "slcan"  # "slcan" (adapter on a pty, own process) or "virtual"
    camera: str = "render"  # "render" (fisheye view of the scene) or a path to an MJPG .avi
    camera_width: int = 640
    camera_height: int = 480
    camera_fps: int = 30
    camera_buffers: int = CameraSection.buffers  # the emulated V4L2 queue, as the rig's
    tracker_rate_hz: int = 250
    # a second camera, "scene": rendered from a fixed viewpoint in front of the table (off: 0)
    scene_camera_fps: int = 0
    scene_camera_width: int = 320
    scene_camera_height: int = 240
    # Constant delivery latencies of the emulated transports, as a latency calibration would
    # measure them (the envelope of arrival - capture): USB bursts, pty, pipe.
    latency_us: dict[str, int] = field(
        default_factory=lambda: {
            "fsr": 240,
            "exo": 0,
            "camera/wrist": 0,
            "camera/scene": 0,
            "tracker": 630,
        }
    )


@dataclass
class SimHandles:
    """The simulated rig's emulators, so that tests and benchmarks can compare what was sent
    (and inject faults). Read the exo log and the tracker log before `RigSession.close()`."""

    fsr: Any  # uvta.sim.fsr_emulator.FsrEmulator: .sent(), .unplug(s)
    exo: Any  # SlcanEmulator or EncoderNodes: .log()
    camera: Any  # the camera's PacedSource: .log
    tracker_log: Path  # the tracker child's pose file (uvta.sim.tracker_emulator format)
    scene_t0_ns: int  # host monotonic ns of scene time 0
    scene_camera: Any = None  # the scene camera's RenderedSource, when there is one

    def wait_for_cycle(self, stop: threading.Event, lead_s: float = 0.3) -> None:
        """Wait until just before the scripted demonstration's next cycle, as an operator
        starts recording before reaching, so that an unattended episode begins with an open,
        untouched hand (the tactile baseline). Returns early when `stop` is set."""
        from uvta.sim.scene import SceneConfig

        cycle_ns = int(SceneConfig().cycle_s * 1e9)
        now = time.monotonic_ns()
        start = self.scene_t0_ns - int(lead_s * 1e9)
        start += -(-(now - start) // cycle_ns) * cycle_ns  # the next cycle start at or after now
        stop.wait((start - now) / 1e9)


def open_sim(options: SimOptions) -> RigSession:
    """Start every emulator on one scene clock and the real drivers against them."""
    from uvta.drivers.camera import FisheyeCamera
    from uvta.drivers.exo import ExoConfig, ExoDriver
    from uvta.drivers.fsr import FsrConfig, FsrDriver
    from uvta.drivers.video_file import VideoFileSource
    from uvta.sim.camera_emulator import RenderProcessSource
    from uvta.sim.exo_emulator import EmulatorConfig, EncoderNodes
    from uvta.sim.fsr_emulator import FsrEmulator, FsrEmulatorConfig
    from uvta.sim.scene import SceneConfig
    from uvta.sim.slcan_emulator import SlcanEmulator
    from uvta.sim.tracker_emulator import SyntheticChildTrackerSource

    workdir = Path(tempfile.mkdtemp(prefix="uvta-sim-"))
    closers: list[Callable[[], None]] = [lambda: shutil.rmtree(workdir, ignore_errors=True)]
    # The demonstration starts as the rig opens: no emulator samples a scene time before 0.
    scene_t0_ns = time.monotonic_ns()
    try:
        fsr_emu = FsrEmulator(
            FsrEmulatorConfig(
                rate_hz=options.fsr_rate_hz,
                skew_ppm=options.fsr_skew_ppm,
                offset_us=options.fsr_offset_us,
                seq_start=options.fsr_seq_start,
                half_frame_at_start=options.fsr_half_frame_at_start,
                seed=options.seed,
                scene_seed=options.seed,
                scene_t0_ns=scene_t0_ns,
            ),
            workdir=workdir / "fsr",
        ).start()
        closers.append(fsr_emu.stop)
        fsr = FsrDriver(FsrConfig(port=fsr_emu.port, rate_hz=options.fsr_rate_hz))

        exo_cfg = EmulatorConfig(seed=options.seed, scene_t0=scene_t0_ns / 1e9)
        if options.exo_transport == "slcan":
            (workdir / "exo").mkdir()
            exo_emu: Any = SlcanEmulator(workdir / "exo", exo_cfg).start()
            closers.append(exo_emu.close)
            exo = ExoDriver(
                ExoConfig(interface="slcan", channel=exo_emu.channel, rate_hz=options.exo_rate_hz)
            )
        else:
            channel = f"uvta-sim-{id(workdir)}"
            exo_emu = EncoderNodes.on_virtual(channel, exo_cfg).start()
            closers.append(exo_emu.stop)
            exo = ExoDriver(
                ExoConfig(interface="virtual", channel=channel, rate_hz=options.exo_rate_hz)
            )

        if options.camera == "render":  # rendered in its own process, as a camera's own chip
            source = RenderProcessSource(
                SceneConfig(seed=options.seed),
                options.camera_width,
                options.camera_height,
                options.camera_fps,
                scene_t0_ns=scene_t0_ns,
                buffers=options.camera_buffers,
            )
            closers.append(source.stop)
        else:
            source = VideoFileSource(options.camera, buffers=options.camera_buffers)
        camera = FisheyeCamera(source, nominal_fps=source.fps)
        scene_source, scene_camera = None, []
        if options.scene_camera_fps:
            from uvta.sim.camera_emulator import RenderedSource
            from uvta.sim.fisheye_render import SCENE_CAMERA_POSE
            from uvta.sim.scene import Scene

            scene_source = RenderedSource(
                Scene(SceneConfig(seed=options.seed)),
                options.scene_camera_width,
                options.scene_camera_height,
                options.scene_camera_fps,
                scene_t0_ns=scene_t0_ns,
                fixed_pose=SCENE_CAMERA_POSE,
                buffers=options.camera_buffers,
            )
            scene_camera = [FisheyeCamera(scene_source, "camera/scene", scene_source.fps)]

        tracker_log = workdir / "tracker-poses.csv"
        trackers = SyntheticChildTrackerSource(
            SceneConfig(seed=options.seed),
            rate_hz=options.tracker_rate_hz,
            seed=options.seed,
            scene_t0_ns=scene_t0_ns,
            log_path=tracker_log,
        )
    except BaseException:
        for close in reversed(closers):
            close()
        raise
    description = {
        "source": f"simulated rig (seed {options.seed})",
        "simulated": True,
        **asdict(options),
    }
    latency = {k: v * 1000 for k, v in options.latency_us.items()}
    handles = SimHandles(fsr_emu, exo_emu, source, tracker_log, scene_t0_ns, scene_source)
    devices: list[Device] = [fsr, exo, camera, *scene_camera, trackers]
    return RigSession(
        devices, closers, simulated_calibration(), latency, description, "", sim=handles
    )


def simulated_calibration() -> RigCalibration:
    """The simulated rig's ground truth, as a calibration would find it."""
    from uvta.sim.scene import WRIST_T_CAMERA, WRIST_T_TRACKER

    return RigCalibration(
        wrist_T_tracker=WRIST_T_TRACKER.copy(),
        wrist_T_camera=WRIST_T_CAMERA.copy(),
        rig_name="simulated",
        created="2026-01-01T00:00:00+00:00",
        inputs={"extrinsics": "simulated rig ground truth"},
    )


def open_sim_rig(
    seed: int = 0, scene_camera: bool = False, options: SimOptions | None = None
) -> RigSession:
    """The simulated rig by name (the `uvta.capture` entry point): default options, a seed
    and, with `scene_camera`, a scene camera at 15 fps beside the wrist camera."""
    return open_sim(options or SimOptions(seed=seed, scene_camera_fps=15 if scene_camera else 0))
