"""From a rig file (or the simulated rig) to running devices, episode metadata and a recorder.

This is the one place where capture meets concrete drivers; the recorder itself only sees
`drivers.base.Device`. The simulated rig starts every emulator on one shared scene clock, each
behind its real OS channel: the FSR board on a pty in its own process, the exoskeleton behind
an slcan adapter on a pty in its own process, the fisheye renderer behind the camera's frame
source, and the trackers in a child process like libsurvive.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibration.store import RigCalibration, simulated_calibration, software_version
from capture.episode import EpisodeFileConfig
from capture.recorder import Recorder
from capture.rig import CameraSection, ExoSection, FsrSection, Rig, TrackersSection
from capture.topics import MessageBuilder
from drivers.base import Device, DeviceError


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
    # Constant delivery latencies of the emulated transports, as a latency calibration would
    # measure them (the envelope of arrival - capture): USB bursts, pty, pipe.
    latency_us: dict[str, int] = field(
        default_factory=lambda: {"fsr": 240, "exo": 0, "camera/wrist": 0, "tracker": 630}
    )


@dataclass
class SimHandles:
    """The simulated rig's emulators, so that tests and benchmarks can compare what was sent
    (and inject faults). Read the exo log and the tracker log before `RigSession.close()`."""

    fsr: Any  # drivers.fsr_emulator.FsrEmulator: .sent(), .unplug(s)
    exo: Any  # SlcanEmulator or EncoderNodes: .log()
    camera: Any  # the camera's PacedSource: .log
    tracker_log: Path  # the tracker child's pose file (drivers.tracker_emulator format)
    scene_t0_ns: int  # host monotonic ns of scene time 0


class RigSession:
    """The devices of one capture run, what started them, and what describes them."""

    def __init__(
        self,
        devices: list[Device],
        closers: list[Callable[[], None]],
        calibration: RigCalibration | None,
        latency_ns: dict[str, int],
        rig_description: dict[str, Any],
        rig_text: str,
        sim: SimHandles | None = None,
    ) -> None:
        self.devices = devices
        self.calibration = calibration  # the simulated rig knows its own ground truth
        self.latency_ns = latency_ns
        self.rig_description = rig_description
        self.rig_text = rig_text
        self.sim = sim  # the emulators behind a simulated rig, None for real hardware
        self._closers = closers

    def describe(self) -> str:
        """One line: what is recording."""
        return ", ".join(d.stream for d in self.devices) + f" ({self.rig_description['source']})"

    def recorder(
        self,
        calibration: RigCalibration | None,
        file_config: EpisodeFileConfig | None = None,
        on_sample: Callable[..., None] | None = None,
        retarget: bool = True,
    ) -> Recorder:
        """A recorder over these devices, placing the wrist and camera by `calibration`;
        with `retarget` (and an exoskeleton) it also writes the retargeted hand."""
        if calibration is None:
            builder = MessageBuilder(np.eye(4), np.eye(4))  # uncalibrated: raw frames
        else:
            builder = MessageBuilder(calibration.wrist_T_tracker, calibration.wrist_T_camera)
        retargeter = None
        if retarget and any(d.stream == "exo" for d in self.devices):
            from capture.retarget import OnlineRetargeter
            from ik import SharpaIK, load_exo

            retargeter = OnlineRetargeter(load_exo(), SharpaIK())
        return Recorder(self.devices, builder, self.latency_ns, file_config, on_sample, retargeter)

    def metadata(
        self,
        *,
        task: str,
        episode_id: str,
        operator: str,
        glove: str,
        started: str,
        calibration: RigCalibration | None,
    ) -> dict[str, dict[str, str]]:
        """The `uvta.session` and `uvta.calibration` metadata records of one episode."""
        session = {
            "task": task,
            "episode_id": episode_id,
            "operator": operator,
            "glove": glove,
            "embodiment": "human",
            "software_version": software_version(),
            "start_time": started,
            "rig": json.dumps(self.rig_description, sort_keys=True),
            "calibrated": "true" if calibration else "false",
            "calibration_id": calibration.calibration_id if calibration else "",
        }
        if calibration is None:
            cal = {"status": "uncalibrated"}
        else:
            cal = {
                "status": "calibrated",
                "calibration_id": calibration.calibration_id,
                "json": calibration.to_json(),
            }
        return {"uvta.session": session, "uvta.calibration": cal}

    def attachments(self) -> list[tuple[str, bytes, str]]:
        """Files stored in every episode: the rig file as read."""
        if not self.rig_text:
            return []
        return [("rig.toml", self.rig_text.encode(), "application/toml")]

    def close(self) -> None:
        """Stop the emulators and remove their temporary files; safe twice."""
        while self._closers:
            # one emulator failing to stop must not keep the others running
            with contextlib.suppress(Exception):
                self._closers.pop()()


def _latency(sections: dict[str, Any]) -> dict[str, int]:
    return {name: int(s.latency_us) * 1000 for name, s in sections.items() if s is not None}


def open_rig(
    rig: Rig | None, sim_seed: int | None = None, sim: SimOptions | None = None
) -> RigSession:
    """Build the devices of a rig file, or of the simulated rig when `rig` is None."""
    if rig is None:
        return open_sim(sim or SimOptions(seed=sim_seed or 0))
    devices: list[Device] = []
    if rig.fsr:
        devices.append(_fsr(rig.fsr))
    if rig.exo:
        devices.append(_exo(rig.exo))
    if rig.camera:
        devices.append(_camera(rig.camera))
    if rig.trackers:
        devices.append(_trackers(rig.trackers))
    if not devices:
        raise DeviceError(
            rig.source,
            "sections",
            "the rig file names no device",
            "add [fsr], [exo], [camera] and/or [trackers]",
        )
    sections = {"fsr": rig.fsr, "exo": rig.exo, "camera/wrist": rig.camera, "tracker": rig.trackers}
    description = {
        "source": rig.source,
        "simulated": False,
        **{k: asdict(v) for k, v in sections.items() if v is not None},
    }
    return RigSession(devices, [], None, _latency(sections), description, rig.text)


def _fsr(s: FsrSection) -> Device:
    from drivers.fsr import FsrConfig, FsrDriver

    return FsrDriver(FsrConfig(port=s.port, baudrate=s.baudrate, rate_hz=s.rate_hz))


def _exo(s: ExoSection) -> Device:
    from drivers.exo import ExoConfig, ExoDriver
    from drivers.exo_codec import ExoCalibration

    cal = ExoCalibration.load(s.calibration) if s.calibration else ExoCalibration()
    return ExoDriver(
        ExoConfig(
            interface=s.interface,
            channel=s.channel,
            bitrate=s.bitrate,
            rate_hz=s.rate_hz,
            send_sync=s.send_sync,
            calibration=cal,
        )
    )


def _camera(s: CameraSection) -> Device:
    from drivers.camera import FisheyeCamera, V4L2Source

    src = s.source
    if isinstance(src, int) or str(src).startswith("/dev/"):
        source = V4L2Source(src, s.width, s.height, s.fps, s.exposure, s.buffers)
        return FisheyeCamera(source, nominal_fps=s.fps)
    from drivers.camera_emulator import VideoFileSource

    if not Path(src).is_file():
        raise DeviceError(
            f"camera {src}",
            "source",
            "no such video file or device",
            "give a device index, /dev/videoN or an existing video file",
        )
    return FisheyeCamera(VideoFileSource(src), nominal_fps=None)


def _trackers(s: TrackersSection) -> Device:
    from drivers.tracker import TrackerConfig, open_tracker_source

    if not s.reference_serial or not s.wrist_serial:
        raise DeviceError(
            "tracker",
            "reference_serial/wrist_serial",
            "both serials are needed",
            "set them to the serials libsurvive prints (LHR-...)",
        )
    config = TrackerConfig(
        roles={s.reference_serial: "reference", s.wrist_serial: "wrist"},
        backend=s.backend,
        replay_path=s.replay_file or None,
    )
    return open_tracker_source(config)


def open_sim(options: SimOptions) -> RigSession:
    """Start every emulator on one scene clock and the real drivers against them."""
    from drivers.camera import FisheyeCamera
    from drivers.camera_emulator import RenderedSource, VideoFileSource
    from drivers.exo import ExoConfig, ExoDriver
    from drivers.exo_emulator import EmulatorConfig, EncoderNodes
    from drivers.fsr import FsrConfig, FsrDriver
    from drivers.fsr_emulator import FsrEmulator, FsrEmulatorConfig
    from drivers.scene import Scene, SceneConfig
    from drivers.slcan_emulator import SlcanEmulator
    from drivers.tracker_emulator import SyntheticChildTrackerSource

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

        scene = Scene(SceneConfig(seed=options.seed))
        if options.camera == "render":
            source = RenderedSource(
                scene,
                options.camera_width,
                options.camera_height,
                options.camera_fps,
                scene_t0_ns=scene_t0_ns,
                buffers=options.camera_buffers,
            )
        else:
            source = VideoFileSource(options.camera, buffers=options.camera_buffers)
        camera = FisheyeCamera(source, nominal_fps=source.fps)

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
    handles = SimHandles(fsr_emu, exo_emu, source, tracker_log, scene_t0_ns)
    devices: list[Device] = [fsr, exo, camera, trackers]
    return RigSession(
        devices, closers, simulated_calibration(), latency, description, "", sim=handles
    )
