"""The rig file: TOML -> typed sections, with errors that name the key and its line.

A missing section disables that device. Unknown keys and wrong types are errors, not
warnings: a typo in a lab's rig file must not silently record with defaults.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from uvta.tomlsection import line_of, section, tomllib


class RigFileError(ValueError):
    """A rig file problem: one line with the file, the line, the key and what to do."""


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
    """[camera]: the wrist fisheye. source: device index, /dev/videoN or a video file."""

    source: int | str = 0
    width: int = 1280
    height: int = 800
    fps: int = 60
    exposure: int = 100  # V4L2 absolute exposure units (100 us), fixed
    buffers: int = 8  # V4L2 capture queue: frames the grab thread may fall behind
    latency_us: int = 0


@dataclass(frozen=True)
class TrackersSection:
    """[trackers]: the two VIVE trackers, roles by serial number."""

    backend: str = "survive"  # "survive" or "replay"
    reference_serial: str = ""
    wrist_serial: str = ""
    replay_file: str = ""  # for backend = "replay"
    # libsurvive's own options, passed through, e.g. ["--v", "100"] or its simulator
    survive_args: list[str] = field(default_factory=list)
    survive_path: str = ""  # folder holding pysurvive (a `pip install --target` folder)
    latency_us: int = 0


@dataclass(frozen=True)
class Rig:
    """The whole rig; None marks a device that is not part of it."""

    fsr: FsrSection | None = None
    exo: ExoSection | None = None
    camera: CameraSection | None = None
    trackers: TrackersSection | None = None
    source: str = "<defaults>"  # where it was read from, for messages and metadata
    text: str = field(default="", repr=False)  # the file as read, stored in each episode


_POSITIVE = ("rate_hz", "fps", "width", "height", "bitrate", "buffers")
_SECTIONS: dict[str, type] = {
    "fsr": FsrSection,
    "exo": ExoSection,
    "camera": CameraSection,
    "trackers": TrackersSection,
}


def parse_rig(text: str, source: str = "<rig>") -> Rig:
    """Parse rig TOML text; raises RigFileError naming file, line and key."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise RigFileError(f"{source}: not valid TOML: {e}") from None
    sections: dict[str, Any] = {}
    for name, body in data.items():
        cls = _SECTIONS.get(name)
        if cls is None:
            raise RigFileError(
                f"{source}:{line_of(text, name) or '?'}: unknown section [{name}]; known "
                "sections: " + ", ".join(f"[{s}]" for s in _SECTIONS)
            )
        built = section(cls, body, name, error=RigFileError, where=source, text=text)
        for key in body:
            value = getattr(built, key)
            if key.endswith(_POSITIVE) and isinstance(value, int | float) and value <= 0:
                raise RigFileError(
                    f"{source}:{line_of(text, name, key) or '?'}: [{name}] {key} must be "
                    f"positive, got {value}"
                )
        sections[name] = built
    return Rig(**sections, source=source, text=text)


def load_rig(path: Path) -> Rig:
    """Read and parse a rig file; raises RigFileError for a missing or unreadable file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RigFileError(
            f"{path}: rig file not found; pass --rig with an existing file, "
            "or --sim to record from the simulated rig"
        ) from None
    except (OSError, UnicodeDecodeError) as e:
        raise RigFileError(f"{path}: cannot read the rig file ({e})") from None
    return parse_rig(text, str(path))
