"""The rig calibration file: one versioned JSON document per rig.

It holds the transforms capture needs to turn tracker poses into wrist poses and to place the
camera (`wrist_T_tracker`, `wrist_T_camera`, 4x4, metres), and whatever else the calibration
tools produced (camera intrinsics, exo zero offsets, FSR rest levels), each with where it came
from. Capture embeds the whole document in every episode's metadata.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uvta.version import software_version

FORMAT_VERSION = 1


class CalibrationError(ValueError):
    """A calibration problem for the user, one line: which input, what is wrong, what to do."""


def _rigid(name: str, value: Any, source: str) -> np.ndarray:
    m = np.asarray(value, dtype=float)
    if m.shape != (4, 4):
        raise CalibrationError(f"{source}: {name} must be a 4x4 matrix, got shape {m.shape}")
    r = m[:3, :3]
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or not np.isclose(np.linalg.det(r), 1.0):
        raise CalibrationError(f"{source}: {name} is not a rigid transform (rotation part)")
    if not np.allclose(m[3], [0, 0, 0, 1]):
        raise CalibrationError(f"{source}: {name} last row must be 0 0 0 1")
    return m


@dataclass
class RigCalibration:
    """Everything calibrated about one rig."""

    wrist_T_tracker: np.ndarray  # wrist tracker pose in the wrist frame
    wrist_T_camera: np.ndarray  # camera optical frame in the wrist frame
    rig_name: str = "rig"
    created: str = ""  # ISO date-time of the newest result
    software_version: str = field(default_factory=software_version)
    sections: dict[str, Any] = field(default_factory=dict)  # intrinsics, exo, fsr results
    inputs: dict[str, str] = field(default_factory=dict)  # what each result was computed from

    @property
    def calibration_id(self) -> str:
        """Content hash, so an episode names exactly the calibration it was recorded with."""
        return hashlib.sha256(self.to_json(with_id=False).encode()).hexdigest()[:16]

    def to_dict(self, with_id: bool = True) -> dict[str, Any]:
        """The JSON document as a dict."""
        doc = {
            "format_version": FORMAT_VERSION,
            "rig_name": self.rig_name,
            "created": self.created,
            "software_version": self.software_version,
            "wrist_T_tracker": self.wrist_T_tracker.tolist(),
            "wrist_T_camera": self.wrist_T_camera.tolist(),
            "sections": self.sections,
            "inputs": self.inputs,
        }
        if with_id:
            doc["calibration_id"] = self.calibration_id
        return doc

    def to_json(self, with_id: bool = True) -> str:
        """Canonical JSON text (sorted keys)."""
        return json.dumps(self.to_dict(with_id), sort_keys=True, indent=1)

    def save(self, path: Path) -> None:
        """Write the file (stamping `created` if empty)."""
        if not self.created:
            self.created = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        Path(path).write_text(self.to_json() + "\n", encoding="utf-8")

    @classmethod
    def from_dict(cls, doc: dict[str, Any], source: str = "<calibration>") -> RigCalibration:
        """Validate and build from a parsed document."""
        version = doc.get("format_version")
        if version != FORMAT_VERSION:
            raise CalibrationError(
                f"{source}: format_version {version!r} is not {FORMAT_VERSION}; "
                "re-run uvta-calibrate with this version"
            )
        for key in ("wrist_T_tracker", "wrist_T_camera"):
            if key not in doc:
                raise CalibrationError(f"{source}: missing {key}; run uvta-calibrate extrinsics")
        return cls(
            wrist_T_tracker=_rigid("wrist_T_tracker", doc["wrist_T_tracker"], source),
            wrist_T_camera=_rigid("wrist_T_camera", doc["wrist_T_camera"], source),
            rig_name=str(doc.get("rig_name", "rig")),
            created=str(doc.get("created", "")),
            software_version=str(doc.get("software_version", "")),
            sections=dict(doc.get("sections", {})),
            inputs={str(k): str(v) for k, v in dict(doc.get("inputs", {})).items()},
        )

    @classmethod
    def load(cls, path: Path) -> RigCalibration:
        """Read a calibration file; one-line CalibrationError when it is missing or bad."""
        try:
            doc = json.loads(Path(path).read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise CalibrationError(
                f"{path}: calibration file not found; run uvta-calibrate or pass another file"
            ) from None
        except (OSError, ValueError) as e:
            raise CalibrationError(f"{path}: cannot read the calibration ({e})") from None
        if not isinstance(doc, dict):
            raise CalibrationError(f"{path}: not a calibration document (expected an object)")
        return cls.from_dict(doc, str(path))


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def load_document(path: Path) -> dict[str, Any]:
    """The calibration document at `path` as a dict, or a new empty one if there is none.

    Unlike `RigCalibration.load` this accepts a file that has some sections but not yet the
    extrinsics, so the calibrations can be run in any order.
    """
    path = Path(path)
    if not path.exists():
        return {
            "format_version": FORMAT_VERSION,
            "rig_name": path.stem,
            "sections": {},
            "inputs": {},
        }
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise CalibrationError(f"{path}: cannot read the calibration ({e})") from None
    if not isinstance(doc, dict):
        raise CalibrationError(f"{path}: not a calibration document (expected an object)")
    if doc.get("format_version") != FORMAT_VERSION:
        raise CalibrationError(
            f"{path}: format_version {doc.get('format_version')!r} is not {FORMAT_VERSION}; "
            "move it aside and re-run uvta-calibrate"
        )
    return doc


def update_section(
    path: Path,
    section: str,
    result: dict[str, Any],
    input_id: str,
    transforms: dict[str, np.ndarray] | None = None,
) -> dict[str, Any]:
    """Replace one section of the rig's calibration file, keep the others, and save it.

    The section is stamped with the date and tool version; `transforms` (wrist_T_tracker,
    wrist_T_camera) go to the top level where capture reads them. Returns the document.
    """
    path = Path(path)
    doc = load_document(path)
    now, version = _now(), software_version()
    doc.setdefault("sections", {})[section] = {**result, "date": now, "tool_version": version}
    doc.setdefault("inputs", {})[section] = input_id
    for key, value in (transforms or {}).items():
        doc[key] = _rigid(key, value, str(path)).tolist()
    doc["created"], doc["software_version"] = now, version
    doc.pop("calibration_id", None)
    if "wrist_T_tracker" in doc and "wrist_T_camera" in doc:
        doc = RigCalibration.from_dict(doc, str(path)).to_dict()
    else:  # not usable by capture yet, but still named by its content
        text = json.dumps(doc, sort_keys=True, indent=1)
        doc["calibration_id"] = hashlib.sha256(text.encode()).hexdigest()[:16]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, sort_keys=True, indent=1) + "\n", encoding="utf-8")
    tmp.replace(path)
    return doc
