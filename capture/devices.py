"""The device registry: one row per device kind, everything capture knows of it.

A row holds the kind's one name (its rig section, its device stream, its status lines), the
rig section's dataclass, the driver factory, the payload its samples carry, the payload ->
episode message conversion and how the live view decimates it. The rig parser, the session
builder, the message builder and the live view read these rows instead of naming kinds, in
the manner of python-can's interface table: a driver is imported only when a rig uses it.

Adding a kind is a driver module plus one `register(DeviceKind(...))`; a package of its own
makes capture find it by naming that module in its `uvta.devices` entry-point group. A kind
with `named` instances (the camera) is written `[camera.wrist]`, `[camera.scene]`, ...; its
bare section (`[camera]`) is the `default` instance, and each instance is its own device
stream ("camera/scene") and topic (`/camera/scene/image`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Literal

from uvta.archive.schema import CompressedImage, ExoSample, FsrSample, set_time
from uvta.archive.topics import CAMERA, EXO, FSR, camera_image_topic
from uvta.drivers.base import (
    CameraFrame,
    Device,
    DeviceError,
    ExoReading,
    FsrReading,
    Sample,
    TrackerPose,
)


@dataclass(frozen=True)
class Out:
    """One message to write."""

    topic: str
    message: Any


#: (builder, sample, capture time epoch ns) -> the messages of one sample; `builder` is the
#: capture.messages.MessageBuilder, for kinds whose messages need state across samples (/tf).
ToMessages = Callable[[Any, Sample, int], Iterator[Out]]


@dataclass(frozen=True)
class DeviceKind:
    """One device kind, as the rig file, the drivers, the episode and the live view see it."""

    name: str  # the rig section, the device stream, the status lines: "fsr", "camera"
    section: type  # the rig section's dataclass (a frozen dataclass with defaults)
    open: Callable[[Any, str], Device]  # (section, device stream) -> a driver, not started
    payload: type  # what its samples carry (uvta.drivers.base)
    messages: ToMessages
    live: Literal["image", "series", "pose"] = "series"  # the live view's rate for it
    where: tuple[str, ...] = ()  # section keys that say where the device is (status lines)
    named: bool = False  # instances by name: [camera.wrist], [camera.scene]
    default: str = ""  # with `named`: the instance a bare section is ("wrist")
    aliases: tuple[str, ...] = field(default=())  # older section names still read

    def stream(self, instance: str = "") -> str:
        """The device stream of an instance ("camera/scene"), or of the kind ("fsr")."""
        instance = instance or self.default
        return f"{self.name}/{instance}" if self.named else self.name


KINDS: dict[str, DeviceKind] = {}
_BY_PAYLOAD: dict[type, DeviceKind] = {}  # payload type -> kind, filled as samples come
PLUGINS = "uvta.devices"  # the entry-point group other packages' device modules are named in
log = logging.getLogger(__name__)


def register(kind: DeviceKind) -> DeviceKind:
    """Add a kind to the registry (a lab's own device: its driver module calls this)."""
    others = [k for k in KINDS.values() if k is not kind]
    taken = {n for k in others for n in (k.name, *k.aliases)}
    if {kind.name, *kind.aliases} & taken or any(k.payload is kind.payload for k in others):
        raise ValueError(f"device kind {kind.name}: its name or payload is another kind's")
    KINDS[kind.name] = kind
    _BY_PAYLOAD.clear()
    return kind


def kind_named(section: str) -> DeviceKind | None:
    """The kind a rig section name (or an older alias of it) stands for."""
    return KINDS.get(section) or next((k for k in KINDS.values() if section in k.aliases), None)


def kind_of_stream(stream: str) -> DeviceKind:
    """The kind a device or sample stream belongs to ("camera/scene", "tracker/wrist")."""
    return KINDS[stream.split("/", 1)[0]]


def kind_of_payload(payload: Any) -> DeviceKind | None:
    """The kind whose samples carry this payload."""
    kind = _BY_PAYLOAD.get(type(payload))
    if kind is None:
        kind = next((k for k in KINDS.values() if isinstance(payload, k.payload)), None)
        if kind is not None:
            _BY_PAYLOAD[type(payload)] = kind
    return kind


def load_plugins() -> None:
    """Import the device modules other packages name in the `uvta.devices` entry-point group
    (each registers its kinds); one that fails to import is left out, with a warning."""
    for ep in entry_points(group=PLUGINS):
        try:
            ep.load()
        except Exception as e:  # a broken add-on must not stop the rig's other devices
            log.warning("device kind %s (%s) not loaded: %s", ep.name, ep.value, e)


# -- the rig file's sections ----------------------------------------------------------------
@dataclass(frozen=True)
class FsrSection:
    """[fsr]: the fingertip FSR board. port: any pyserial URL or device path."""

    port: str = "/dev/ttyACM0"
    rate_hz: int = 1000
    baudrate: int = 2_000_000
    latency_us: int = 0  # constant USB delivery latency, from calibration


@dataclass(frozen=True)
class ExoSection:
    """[exo]: the exoskeleton encoders, as python-can takes them."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000
    rate_hz: int = 500
    send_sync: bool = True  # false when the adapter generates SYNC itself
    calibration: str = ""  # exo calibration TOML (zero offsets, directions)
    latency_us: int = 0


@dataclass(frozen=True)
class CameraSection:
    """[camera.NAME] (a bare [camera] is the wrist camera). source: device index,
    /dev/videoN or a video file."""

    source: int | str = 0
    width: int = 1280
    height: int = 800
    fps: int = 60
    exposure: int = 100  # V4L2 absolute exposure units (100 us), fixed
    buffers: int = 8  # V4L2 capture queue: frames the grab thread may fall behind
    latency_us: int = 0


@dataclass(frozen=True)
class TrackersSection:
    """[tracker] (or [trackers]): the two VIVE trackers, roles by serial number."""

    backend: str = "survive"  # "survive" or "replay"
    reference_serial: str = ""
    wrist_serial: str = ""
    replay_file: str = ""  # for backend = "replay"
    # libsurvive's own options, passed through, e.g. ["--v", "100"] or its simulator
    survive_args: list[str] = field(default_factory=list)
    survive_path: str = ""  # folder holding pysurvive (a `pip install --target` folder)
    latency_us: int = 0


# -- driver factories: each imports its driver when a rig uses it -----------------------------
def fsr_driver(s: FsrSection, stream: str = "fsr") -> Device:
    """The FSR driver a rig file's [fsr] section describes."""
    from uvta.drivers.fsr import FsrConfig, FsrDriver

    return FsrDriver(FsrConfig(port=s.port, baudrate=s.baudrate, rate_hz=s.rate_hz))


def exo_driver(s: ExoSection, calibrated: bool = True) -> Device:
    """The exo driver a rig file's [exo] section describes; `calibrated=False` ignores its
    calibration TOML (calibrating reads the raw counts)."""
    from uvta.drivers.exo import ExoConfig, ExoDriver
    from uvta.drivers.exo_codec import ExoCalibration

    use = s.calibration if calibrated else None
    cal = ExoCalibration.load(use) if use else ExoCalibration()
    return ExoDriver(
        ExoConfig(
            interface=s.interface,
            channel=s.channel,
            bitrate=s.bitrate,
            rate_hz=s.rate_hz,
            send_sync=s.send_sync,
            calibration=cal,
            calibration_source=f"exo TOML {use}" if use else "none",
        )
    )


def camera_driver(s: CameraSection, stream: str = "camera/wrist") -> Device:
    """The camera a rig file's [camera.NAME] section describes: V4L2 or a video file."""
    from uvta.drivers.camera import FisheyeCamera, V4L2Source

    src = s.source
    if isinstance(src, int) or str(src).startswith("/dev/"):
        source = V4L2Source(src, s.width, s.height, s.fps, s.exposure, s.buffers)
        return FisheyeCamera(source, stream, nominal_fps=s.fps)
    from uvta.drivers.video_file import VideoFileSource

    if not Path(src).is_file():
        raise DeviceError(
            f"{stream} {src}",
            "source",
            "no such video file or device",
            "give a device index, /dev/videoN or an existing video file",
        )
    return FisheyeCamera(VideoFileSource(src), stream, nominal_fps=None)


def tracker_driver(s: TrackersSection, stream: str = "tracker") -> Device:
    """The tracker source a rig file's [tracker] section describes."""
    from uvta.drivers.tracker import TrackerConfig, open_tracker_source

    if not s.reference_serial or not s.wrist_serial:
        raise DeviceError(
            stream,
            "reference_serial/wrist_serial",
            "both serials are needed",
            "set them to the serials libsurvive prints (LHR-...)",
        )
    config = TrackerConfig(
        roles={s.reference_serial: "reference", s.wrist_serial: "wrist"},
        backend=s.backend,
        replay_path=s.replay_file or None,
        survive_args=list(s.survive_args),
        survive_path=s.survive_path or None,
    )
    return open_tracker_source(config)


# -- payload -> episode messages ------------------------------------------------------------
def _fsr_messages(_b: Any, sample: Sample, time_ns: int) -> Iterator[Out]:
    m = FsrSample(
        seq=sample.seq,
        device_time_ns=sample.device_time_ns or 0,
        counts=sample.payload.counts.tolist(),
    )
    set_time(m.timestamp, time_ns)
    yield Out(FSR, m)


def _exo_messages(_b: Any, sample: Sample, time_ns: int) -> Iterator[Out]:
    p = sample.payload
    m = ExoSample(
        seq=sample.seq,
        device_time_ns=sample.device_time_ns or 0,
        sync_counter=p.sync_counter,
        angles=p.angles.tolist(),
        counts=p.counts.tolist(),
    )
    set_time(m.timestamp, time_ns)
    yield Out(EXO, m)


def camera_instance(stream: str) -> str:
    """The camera instance of a stream: "camera/scene" -> "scene" (a bare "camera": wrist)."""
    return stream.split("/", 1)[1] if "/" in stream else CAMERA_KIND.default


def _camera_messages(_b: Any, sample: Sample, time_ns: int) -> Iterator[Out]:
    name = camera_instance(sample.stream)
    # the wrist camera is the /tf frame "camera"; another is its own frame
    frame = CAMERA if name == CAMERA_KIND.default else f"{CAMERA}_{name}"
    m = CompressedImage(frame_id=frame, data=sample.payload.jpeg, format="jpeg")
    set_time(m.timestamp, time_ns)
    yield Out(camera_image_topic(name), m)


def _tracker_messages(builder: Any, sample: Sample, time_ns: int) -> Iterator[Out]:
    return builder.tracker(sample, time_ns)  # poses and the /tf state the builder keeps


register(DeviceKind("fsr", FsrSection, fsr_driver, FsrReading, _fsr_messages, where=("port",)))
register(
    DeviceKind(
        "exo", ExoSection, lambda s, _stream: exo_driver(s), ExoReading, _exo_messages,
        where=("interface", "channel"),
    )
)  # fmt: skip
CAMERA_KIND = register(
    DeviceKind(
        "camera", CameraSection, camera_driver, CameraFrame, _camera_messages, live="image",
        where=("source",), named=True, default="wrist",
    )
)  # fmt: skip
register(
    DeviceKind(
        "tracker", TrackersSection, tracker_driver, TrackerPose, _tracker_messages, live="pose",
        where=("backend",), aliases=("trackers",),
    )
)  # fmt: skip
load_plugins()
