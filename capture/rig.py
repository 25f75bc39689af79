"""The rig file: TOML -> typed sections, with errors that name the key and its line.

Which sections there are is the device registry's (capture.devices): one per device kind,
`[camera.NAME]` for each named camera (a bare `[camera]` is the wrist camera). A missing
section disables that device. Unknown keys and wrong types are errors, not warnings: a typo
in a lab's rig file must not silently record with defaults.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from uvta.capture.devices import (
    KINDS,
    CameraSection,
    ExoSection,
    FsrSection,
    TrackersSection,
    kind_named,
)
from uvta.tomlsection import line_of, section, tomllib

__all__ = [
    "CameraSection",
    "ExoSection",
    "FsrSection",
    "Rig",
    "RigFileError",
    "TrackersSection",
    "load_rig",
    "parse_rig",
]


class RigFileError(ValueError):
    """A rig file problem: one line with the file, the line, the key and what to do."""


@dataclass(frozen=True)
class Rig:
    """The whole rig: device stream ("fsr", "camera/scene") -> its section, in registry
    order; a device that is not part of it is absent."""

    devices: dict[str, Any] = field(default_factory=dict)
    source: str = "<defaults>"  # where it was read from, for messages and metadata
    text: str = field(default="", repr=False)  # the file as read, stored in each episode

    @property
    def fsr(self) -> FsrSection | None:
        return self.devices.get("fsr")

    @property
    def exo(self) -> ExoSection | None:
        return self.devices.get("exo")

    @property
    def camera(self) -> CameraSection | None:
        """The wrist camera."""
        return self.devices.get(KINDS["camera"].stream())

    @property
    def cameras(self) -> dict[str, CameraSection]:
        """Every camera by instance name."""
        return {k.split("/", 1)[1]: v for k, v in self.devices.items() if k.startswith("camera/")}

    @property
    def trackers(self) -> TrackersSection | None:
        return self.devices.get("tracker")


_POSITIVE = ("rate_hz", "fps", "width", "height", "bitrate", "buffers")
_INSTANCE = re.compile(r"[a-z][a-z0-9_]{0,31}")


def _known() -> str:
    return ", ".join(
        f"[{k.name}]" + (f" or [{k.name}.NAME]" if k.named else "") for k in KINDS.values()
    )


def parse_rig(text: str, source: str = "<rig>") -> Rig:
    """Parse rig TOML text; raises RigFileError naming file, line and key."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise RigFileError(f"{source}: not valid TOML: {e}") from None
    found: dict[str, Any] = {}
    for name, body in data.items():
        kind = kind_named(name)
        if kind is None or not isinstance(body, dict):
            raise RigFileError(
                f"{source}:{line_of(text, name) or '?'}: unknown section [{name}]; known "
                f"sections: {_known()}"
            )
        tables = {k: v for k, v in body.items() if isinstance(v, dict)}
        if kind.named and tables:
            if len(tables) != len(body):
                raise RigFileError(
                    f"{source}:{line_of(text, name) or '?'}: [{name}] mixes keys and named "
                    f"instances; put every key under its [{name}.NAME]"
                )
            instances = tables
        else:
            instances = {kind.default: body}
        for instance, keys in instances.items():
            where = f"{name}.{instance}" if tables else name
            if kind.named and not _INSTANCE.fullmatch(instance):
                raise RigFileError(
                    f"{source}:{line_of(text, where) or '?'}: [{where}]: a {name} name is "
                    "lower case letters, digits and _ (e.g. [camera.scene])"
                )
            stream = kind.stream(instance)
            if stream in found:
                raise RigFileError(f"{source}: [{where}] is given twice; keep one")
            found[stream] = _section(kind.section, keys, where, source, text)
    order = {k: i for i, k in enumerate(KINDS)}
    ranked = sorted(found.items(), key=lambda kv: order[kv[0].split("/", 1)[0]])
    return Rig(dict(ranked), source=source, text=text)


def _section(cls: type, body: dict[str, Any], name: str, source: str, text: str) -> Any:
    built = section(cls, body, name, error=RigFileError, where=source, text=text)
    for key in body:
        value = getattr(built, key)
        if key.endswith(_POSITIVE) and isinstance(value, int | float) and value <= 0:
            raise RigFileError(
                f"{source}:{line_of(text, name, key) or '?'}: [{name}] {key} must be "
                f"positive, got {value}"
            )
    return built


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
