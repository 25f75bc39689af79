"""The one interface every rig device speaks: samples out, health counters, user errors.

A driver knows its device and nothing of capture. It is opened with `start(sink)`, hands each
decoded `Sample` to the sink from its own thread, and reports `health()` at any time.
"""

from __future__ import annotations

import abc
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class DeviceError(RuntimeError):
    """A user-facing device problem: one line naming the device, the setting and a fix."""

    def __init__(self, device: str, setting: str, problem: str, fix: str) -> None:
        self.device = device
        self.setting = setting
        self.problem = problem
        self.fix = fix
        super().__init__(f"{device}: {problem} ({setting}); {fix}")


@dataclass(frozen=True, slots=True)
class Sample:
    """One decoded measurement as it left the driver.

    `seq` and `device_time_ns` are unwrapped device counters (monotonic over the driver's
    life); `device_time_ns` is None for devices without their own clock. `host_arrival_ns` is
    `time.monotonic_ns()` when the bytes reached the host. `payload` is device-specific.
    """

    stream: str
    seq: int
    device_time_ns: int | None
    host_arrival_ns: int
    payload: Any


@dataclass(frozen=True, slots=True)
class FsrReading:
    """20 raw ADC counts, finger-major (thumb..little), regions 0-3 each."""

    counts: np.ndarray  # (20,) uint16


@dataclass(frozen=True, slots=True)
class ExoReading:
    """22 joint angles (rad, Sharpa reference order) and the raw 14-bit counts behind them."""

    angles: np.ndarray  # (22,) float64
    counts: np.ndarray  # (22,) uint16
    sync_counter: int  # the SYNC counter byte the nodes latched on


@dataclass(frozen=True, slots=True)
class CameraFrame:
    """The camera's own JPEG bytes, untouched, with the frame size it announced."""

    jpeg: bytes
    width: int
    height: int


@dataclass(frozen=True, slots=True)
class TrackerPose:
    """One tracker pose in the tracking system's world frame (m, quaternion x, y, z, w)."""

    role: str
    serial: str
    position: np.ndarray  # (3,)
    quaternion: np.ndarray  # (4,) x, y, z, w
    tracking: bool = True


SampleSink = Callable[[Sample], None]

_CLK_TCK = float(os.sysconf("SC_CLK_TCK"))


@dataclass
class Health:
    """Counters every driver keeps; `extra` holds device-specific ones."""

    received: int = 0
    dropped: int = 0  # samples the device sent that never arrived (seq gaps)
    crc_errors: int = 0
    reconnects: int = 0
    last_seen_ns: int | None = None
    cpu_s: float = 0.0  # CPU time of the driver's own threads
    state: str = "stopped"  # stopped | running | reconnecting | degraded | failed
    message: str = ""  # last problem, one line, empty when all is well
    extra: dict[str, int | float | str] = field(default_factory=dict)


class CounterUnwrapper:
    """Turns a wrapping `bits`-wide counter into a monotonic integer.

    A step backwards by less than half the range is taken as reordering/duplication and
    reported as such rather than as a wrap.
    """

    def __init__(self, bits: int) -> None:
        self._mod = 1 << bits
        self._half = self._mod >> 1
        self._last: int | None = None  # last raw value
        self._base = 0
        self.value: int | None = None  # last unwrapped value

    def reset(self) -> None:
        self._last = None
        self._base = 0
        self.value = None

    def update(self, raw: int) -> int:
        """Unwrapped value of `raw`; the first call anchors at `raw` itself."""
        if self._last is None:
            self._last = raw
            self.value = raw
            return raw
        step = (raw - self._last) % self._mod
        if step >= self._half:  # backwards: duplicate or reordered, do not advance
            return self.value + step - self._mod  # type: ignore[operator]
        self._last = raw
        self.value += step  # type: ignore[operator]
        return self.value  # type: ignore[return-value]


def thread_cpu_seconds(thread_ids: list[int]) -> float:
    """CPU time consumed so far by the given threads (`threading.get_native_id` values)."""
    total = 0.0
    for tid in thread_ids:
        try:
            with open(f"/proc/self/task/{tid}/stat", "rb") as f:
                fields = f.read().rsplit(b")", 1)[1].split()
            # utime, stime are fields 14 and 15 of stat; after the ")" they sit at 11, 12
            total += (int(fields[11]) + int(fields[12])) / _CLK_TCK
        except (OSError, IndexError, ValueError):
            continue  # thread gone: its time is no longer attributable
    return total


class Device(abc.ABC):
    """A rig device: `start(sink)` begins delivery on the driver's own threads."""

    #: stream name used on every sample, e.g. "fsr", "exo", "camera/wrist"
    stream: str
    #: what `Sample.device_time_ns` is: "device" (the device's own oscillator: capture maps
    #: it to the host clock), "host" (already host monotonic ns, e.g. V4L2 buffer stamps or
    #: the host's SYNC send time) or "none" (always None: arrival time is all there is)
    device_clock: str = "device"

    def __init__(self, stream: str) -> None:
        self.stream = stream
        self._health = Health()
        self._lock = threading.Lock()
        self._thread_ids: list[int] = []
        self._cpu_base = 0.0  # CPU time of threads that already exited

    @abc.abstractmethod
    def start(self, sink: SampleSink) -> None:
        """Open the device and deliver samples to `sink` until `stop()`."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop delivery and release the device; safe to call twice."""

    def health(self) -> Health:
        """A snapshot of the health counters."""
        with self._lock:
            h = Health(**{**self._health.__dict__, "extra": dict(self._health.extra)})
        h.cpu_s = self._cpu_base + thread_cpu_seconds(self._thread_ids)
        return h

    def _register_thread(self) -> None:
        """Called first thing inside each driver thread so its CPU time is counted."""
        with self._lock:
            self._thread_ids.append(threading.get_native_id())

    def _unregister_thread(self) -> None:
        """Called last thing inside a driver thread: keep its CPU time after it exits."""
        tid = threading.get_native_id()
        spent = thread_cpu_seconds([tid])
        with self._lock:
            if tid in self._thread_ids:
                self._thread_ids.remove(tid)
                self._cpu_base += spent

    def _note(self, **changes: Any) -> None:
        """Update health fields under the lock."""
        with self._lock:
            for k, v in changes.items():
                setattr(self._health, k, v)

    def __enter__(self) -> Device:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def monotonic_ns() -> int:
    """The host clock every sample is stamped with."""
    return time.monotonic_ns()
