"""Replay of recorded tracker poses from a pose file: the `replay` tracker backend.

Pose file format (CSV, UTF-8, one pose a row, rows in time order; lines starting with "#"
are comments):

    t_ns,serial,px,py,pz,qx,qy,qz,qw,tracking

`t_ns` is the pose time on the source's own clock (any origin), position in metres in the
tracking system's frame, quaternion x, y, z, w, `tracking` 1 or 0. Floats are written as
Python's shortest round-trip repr, so a file reads back bit-exact.
"""

from __future__ import annotations

import csv
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uvta.drivers.base import DeviceError, Sample, SampleSink, monotonic_ns
from uvta.drivers.tracker import TrackerConfig, TrackerSource

POSE_FILE_COLUMNS = ("t_ns", "serial", "px", "py", "pz", "qx", "qy", "qz", "qw", "tracking")


@dataclass
class PoseRecords:
    """The rows of a pose file as arrays."""

    t_ns: np.ndarray  # (N,) int64
    serial: list[str]
    position: np.ndarray  # (N, 3)
    quaternion: np.ndarray  # (N, 4) x, y, z, w
    tracking: np.ndarray  # (N,) bool


class PoseFileWriter:
    """Writes poses to a pose file; also a `SampleSink` to record any tracker source."""

    def __init__(self, path: str | Path) -> None:
        new = not Path(path).exists() or Path(path).stat().st_size == 0
        self._file = open(path, "a", newline="", encoding="utf-8")  # noqa: SIM115
        self._csv = csv.writer(self._file, lineterminator="\n")
        self._lock = threading.Lock()
        if new:  # on disk at once: a file with no row yet still reads as a pose file
            self._csv.writerow(POSE_FILE_COLUMNS)
            self._file.flush()

    def write(self, t_ns: int, serial: str, position: Any, quaternion: Any, tracking: bool) -> None:
        """Append one pose."""
        row = [int(t_ns), serial, *map(float, position), *map(float, quaternion), int(tracking)]
        with self._lock:
            self._csv.writerow(row)

    def __call__(self, sample: Sample) -> None:
        p = sample.payload
        t = sample.device_time_ns if sample.device_time_ns is not None else sample.host_arrival_ns
        self.write(t, p.serial, p.position, p.quaternion, p.tracking)

    def flush(self) -> None:
        """Push written rows to the OS."""
        with self._lock:
            self._file.flush()

    def close(self) -> None:
        """Flush and close the file."""
        with self._lock:
            self._file.close()

    def __enter__(self) -> PoseFileWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_pose_file(path: str | Path) -> PoseRecords:
    """All rows of a pose file; a DeviceError names the file and line of a bad row."""
    setting = f"replay_path={path}"
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise DeviceError(
            "tracker", setting, f"cannot read the pose file ({exc.strerror})", "check the path"
        ) from exc
    rows = [
        (n, r)
        for n, line in enumerate(text.splitlines(), 1)
        if line and not line.startswith("#")
        for r in csv.reader([line])
    ]
    if not rows or tuple(rows[0][1]) != POSE_FILE_COLUMNS:
        raise DeviceError(
            "tracker",
            setting,
            "not a pose file (bad header)",
            "header must be " + ",".join(POSE_FILE_COLUMNS),
        )
    t, serial, vals, tracking = [], [], [], []
    for n, r in rows[1:]:
        try:
            if len(r) != len(POSE_FILE_COLUMNS):
                raise ValueError(f"{len(r)} columns")
            t.append(int(r[0]))
            serial.append(r[1])
            vals.append([float(x) for x in r[2:9]])
            tracking.append(bool(int(r[9])))
        except ValueError as exc:
            raise DeviceError(
                "tracker", f"{setting} line {n}", f"bad row ({exc})", "fix or remove the row"
            ) from exc
    v = np.array(vals, dtype=np.float64).reshape(-1, 7)
    return PoseRecords(
        np.array(t, dtype=np.int64), serial, v[:, :3], v[:, 3:], np.array(tracking, dtype=bool)
    )


class ReplayTrackerSource(TrackerSource):
    """Replays a pose file in real time (scaled by `speed`); device time is the file's t_ns."""

    def __init__(
        self, config: TrackerConfig, path: str | Path | None = None, speed: float = 1.0
    ) -> None:
        super().__init__(config)
        path = path or config.replay_path
        if not path:
            raise DeviceError(
                "tracker", "replay_path", "backend 'replay' needs a pose file", "set replay_file"
            )
        self.records = read_pose_file(path)
        self.speed = speed
        self.done = threading.Event()

    def _open(self, sink: SampleSink) -> list[tuple[str, Callable[[], None]]]:
        self._activate(sink)
        self.done.clear()
        return [(f"{self.stream}-replay", self._run)]

    def _close(self) -> None:
        self._deactivate()

    def _run(self) -> None:
        rec, n = self.records, len(self.records.t_ns)
        host0 = monotonic_ns()
        i = 0
        while i < n and not self._stop_event.is_set():
            due = host0 + (rec.t_ns[i] - rec.t_ns[0]) / self.speed
            now = monotonic_ns()
            if due > now:
                self._check_tracking(now)
                self._stop_event.wait(min((due - now) / 1e9, 0.02))
                continue
            self._deliver(
                rec.serial[i],
                rec.position[i],
                rec.quaternion[i],
                rec.tracking[i],
                int(rec.t_ns[i]),
                now,
            )
            i += 1
        self.done.set()
