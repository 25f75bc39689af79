"""From a rig file to running devices, episode metadata and a recorder.

This is the one place where capture meets concrete drivers; the recorder itself only sees
`uvta.drivers.base.Device`. Rigs built by code rather than a rig file (the simulated rig, or a
third party's) register themselves in the `uvta.capture` entry-point group and return the same
`RigSession`; capture looks them up there and knows no more of them.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable
from dataclasses import asdict
from importlib.metadata import entry_points
from typing import Any

import numpy as np

from uvta.archive.writer import EpisodeFileConfig
from uvta.capture.devices import KINDS, kind_of_stream
from uvta.capture.messages import MessageBuilder
from uvta.capture.recorder import Recorder
from uvta.capture.rig import Rig
from uvta.drivers.base import Device, DeviceError
from uvta.rig_calibration import RigCalibration
from uvta.version import software_version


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
        sim: Any = None,
    ) -> None:
        self.devices = devices
        self.calibration = calibration  # the simulated rig knows its own ground truth
        self.latency_ns = latency_ns
        self.rig_description = rig_description
        self.rig_text = rig_text
        # what a rig built by code hands back (the simulated rig: its emulators), None for hardware
        self.sim = sim
        self._closers = closers

    def describe(self) -> str:
        """One line: what is recording."""
        return ", ".join(d.stream for d in self.devices) + f" ({self.rig_description['source']})"

    def where(self, stream: str) -> str:
        """A device and where the rig file says it is, e.g. "exo (slcan /dev/ttyACM1)"."""
        section = self.rig_description.get(stream)
        if not isinstance(section, dict) or stream.split("/", 1)[0] not in KINDS:
            return stream
        keys = kind_of_stream(stream).where
        place = " ".join(str(section[k]) for k in keys if k in section)
        return f"{stream} ({place})" if place else stream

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
        _apply_exo_calibration(self.devices, calibration, self.rig_description)
        retargeter = None
        if retarget and any(d.stream == "exo" for d in self.devices):
            from uvta.capture.retarget import OnlineRetargeter
            from uvta.ik import SharpaIK, load_exo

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


#: Where other packages register rigs and recording modes (pyproject.toml's entry points), as
#: pytest finds its plugins: "sim" -> (seed) -> RigSession, "robot_episodes" -> (args) -> rc.
GROUP = "uvta.capture"


def named(name: str) -> Callable[..., Any]:
    """What is registered as `name` in the `uvta.capture` entry-point group, loaded now."""
    for ep in entry_points(group=GROUP):
        if ep.name == name:
            return ep.load()
    raise DeviceError(
        name,
        f"entry-point group {GROUP}",
        "no such rig or mode is installed",
        "install the package that provides it (for uvta's own: pip install -e .)",
    )


def open_named_rig(name: str, **options: Any) -> RigSession:
    """Open a rig registered by name (`GROUP`), e.g. the simulated rig."""
    return named(name)(**options)


def open_rig(rig: Rig) -> RigSession:
    """Build the devices of a rig file, one per section (each camera its own)."""
    devices = [kind_of_stream(stream).open(s, stream) for stream, s in rig.devices.items()]
    if not devices:
        raise DeviceError(
            rig.source,
            "sections",
            "the rig file names no device",
            "add " + ", ".join(f"[{name}]" for name in KINDS) + " (one or more)",
        )
    description = {
        "source": rig.source,
        "simulated": False,
        **{stream: asdict(s) for stream, s in rig.devices.items()},
    }
    return RigSession(devices, [], None, _latency(rig.devices), description, rig.text)


def _apply_exo_calibration(
    devices: list[Device], calibration: RigCalibration | None, description: dict[str, Any]
) -> None:
    """Read the exo through the rig calibration's exo section (what `uvta-calibrate exo`
    wrote), and say in the rig description, stored in every episode, which calibration the
    exo angles went through."""
    from uvta.drivers.exo import ExoDriver
    from uvta.drivers.exo_codec import ExoCalibration

    exo = next((d for d in devices if isinstance(d, ExoDriver)), None)
    if exo is None:
        return
    section = calibration.sections.get("exo") if calibration is not None else None
    if section is not None:
        cal_id = calibration.calibration_id  # type: ignore[union-attr]
        where = f"rig calibration {cal_id}, section exo"
        cal = ExoCalibration.from_section(section, where)
        old, old_source = exo.config.calibration, exo.config.calibration_source
        same = np.array_equal(old.zero, cal.zero) and np.array_equal(old.direction, cal.direction)
        if old_source != "none" and not same:
            raise DeviceError(
                "exo", "calibration",
                f"the rig file's {old_source} and the rig calibration's exo section differ",
                "remove [exo] calibration from the rig file: the rig calibration "
                "(uvta-calibrate exo) is the one source",
            )  # fmt: skip
        date = section.get("date", "")
        exo.use_calibration(cal, f"{where}" + (f" ({date})" if date else ""))
    description["exo_calibration"] = exo.config.calibration_source
