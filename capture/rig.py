"""The rig file: TOML -> typed sections, with errors that name the key and its line.

A missing section disables that device. Unknown keys and wrong types are errors, not
warnings: a typo in a lab's rig file must not silently record with defaults.
"""

from __future__ import annotations

import dataclasses
import re
import sys
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union, get_args, get_origin, get_type_hints

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - 3.10
    import tomli as tomllib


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


_SECTIONS: dict[str, type] = {
    "fsr": FsrSection,
    "exo": ExoSection,
    "camera": CameraSection,
    "trackers": TrackersSection,
}


def _line_of(text: str, section: str, key: str | None) -> int:
    """1-based line of `key` inside `[section]` (or of the header), 0 when not found."""
    current = None
    for n, line in enumerate(text.splitlines(), 1):
        stripped = line.split("#", 1)[0].strip()
        header = re.fullmatch(r"\[\s*([A-Za-z0-9_.-]+)\s*\]", stripped)
        if header:
            current = header.group(1)
            if key is None and current == section:
                return n
            continue
        if current == section and key and re.match(rf"{re.escape(key)}\s*=", stripped):
            return n
    return 0


def _type_ok(value: Any, annotation: Any) -> bool:
    if get_origin(annotation) is list:
        (item,) = get_args(annotation)
        return isinstance(value, list) and all(_type_ok(v, item) for v in value)
    if get_origin(annotation) in (Union, types.UnionType):
        return any(_type_ok(value, a) for a in get_args(annotation))
    if annotation is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if annotation is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, annotation)


def _type_name(annotation: Any) -> str:
    if get_origin(annotation) is list:
        return "a list of strings" if get_args(annotation) == (str,) else "a list"
    if get_origin(annotation) in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(annotation))
    return {int: "an integer", float: "a number", str: "a string", bool: "true/false"}.get(
        annotation, str(annotation)
    )


def parse_rig(text: str, source: str = "<rig>") -> Rig:
    """Parse rig TOML text; raises RigFileError naming file, line and key."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise RigFileError(f"{source}: not valid TOML: {e}") from None
    sections: dict[str, Any] = {}
    for name, body in data.items():
        cls = _SECTIONS.get(name)
        where = f"{source}:{_line_of(text, name, None) or '?'}"
        if cls is None:
            raise RigFileError(
                f"{where}: unknown section [{name}]; known sections: "
                + ", ".join(f"[{s}]" for s in _SECTIONS)
            )
        if not isinstance(body, dict):
            raise RigFileError(f"{where}: '{name}' must be a [{name}] table")
        hints = get_type_hints(cls)
        known = {f.name for f in dataclasses.fields(cls)}
        for key, value in body.items():
            where = f"{source}:{_line_of(text, name, key) or '?'}"
            if key not in known:
                raise RigFileError(
                    f"{where}: unknown key '{key}' in [{name}]; known keys: "
                    + ", ".join(sorted(known))
                )
            if not _type_ok(value, hints[key]):
                raise RigFileError(
                    f"{where}: [{name}] {key} = {value!r} must be {_type_name(hints[key])}"
                )
            positive = ("rate_hz", "fps", "width", "height", "bitrate", "buffers")
            if key.endswith(positive) and not isinstance(value, bool) and value <= 0:
                raise RigFileError(f"{where}: [{name}] {key} must be positive, got {value}")
        sections[name] = cls(**body)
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
