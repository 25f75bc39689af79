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


class Loops:
    """The threads a device (or an emulator) runs until it is stopped, and their CPU time.

    The one thread lifecycle of the project: `start` runs each named loop on its own daemon
    thread, `stop` sets `stop_event` (every loop watches it) and joins them, and the CPU time of
    the loops' threads is counted while they run and kept after they exit.
    """

    def __init__(self) -> None:
        self.stop_event = threading.Event()
        self._threads: list[threading.Thread] = []
        self._ids: list[int] = []
        self._cpu_base = 0.0  # CPU time of threads that already exited
        self._lock = threading.Lock()

    @property
    def started(self) -> bool:
        """Whether loops were started and not yet stopped."""
        return bool(self._threads)

    @property
    def alive(self) -> bool:
        """Whether every started loop is still running."""
        return bool(self._threads) and all(t.is_alive() for t in self._threads)

    def start(self, *loops: tuple[str, Callable[[], None]]) -> None:
        """Run each `(thread name, loop)` on its own thread until `stop()`."""
        if self._threads:
            raise RuntimeError("already started")
        self.stop_event.clear()
        self._threads = [
            threading.Thread(target=self._run, args=(loop,), name=name, daemon=True)
            for name, loop in loops
        ]
        for t in self._threads:
            t.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Ask every loop to end and wait up to `timeout_s` for each; safe to call twice."""
        self.stop_event.set()
        threads, self._threads = self._threads, []
        for t in threads:
            if t is not threading.current_thread():
                t.join(timeout=timeout_s)

    def cpu_seconds(self) -> float:
        """CPU time the loops' threads have used so far."""
        with self._lock:
            ids, base = list(self._ids), self._cpu_base
        return base + thread_cpu_seconds(ids)

    def _run(self, loop: Callable[[], None]) -> None:
        tid = threading.get_native_id()
        with self._lock:
            self._ids.append(tid)
        try:
            loop()
        finally:
            spent = thread_cpu_seconds([tid])
            with self._lock:
                self._ids.remove(tid)
                self._cpu_base += spent


class Device(abc.ABC):
    """A rig device: `start(sink)` begins delivery on the driver's own threads.

    The lifecycle is here, once: a driver writes `_open(sink)` (open the device, raise
    `DeviceError` for a user mistake, return its loops), its loops (which end when
    `self._stop_event` is set) and, where needed, `_wake()` (unblock a loop waiting on the
    device) and `_close()` (release it after the loops ended).
    """

    #: stream name used on every sample, e.g. "fsr", "exo", "camera/wrist"
    stream: str
    #: what `Sample.device_time_ns` is: "device" (the device's own oscillator: capture maps
    #: it to the host clock), "host" (already host monotonic ns, e.g. V4L2 buffer stamps or
    #: the host's SYNC send time) or "none" (always None: arrival time is all there is)
    device_clock: str = "device"
    #: how long `stop()` waits for each loop (a blocked device read can take a while)
    join_timeout_s: float = 5.0

    def __init__(self, stream: str) -> None:
        self.stream = stream
        self._health = Health()
        self._lock = threading.Lock()
        self._loops = Loops()
        self._stop_event = self._loops.stop_event

    def start(self, sink: SampleSink) -> None:
        """Open the device and deliver samples to `sink` until `stop()`."""
        if self._loops.started:
            raise RuntimeError(f"{self.stream}: already started")
        self._stop_event.clear()
        self._loops.start(*self._open(sink))

    def stop(self) -> None:
        """Stop delivery and release the device; safe to call twice."""
        self._stop_event.set()
        self._wake()
        self._loops.stop(self.join_timeout_s)
        self._close()
        self._note(state="stopped")

    @abc.abstractmethod
    def _open(self, sink: SampleSink) -> list[tuple[str, Callable[[], None]]]:
        """Open the device (user mistakes raise DeviceError here, in the caller's thread) and
        return the loops to run, as (thread name, callable)."""

    def _wake(self) -> None:  # noqa: B027 - an optional hook
        """Unblock loops waiting on the device once `_stop_event` is set (default: nothing)."""

    def _close(self) -> None:  # noqa: B027 - an optional hook
        """Release the device after the loops have ended (default: nothing)."""

    def health(self) -> Health:
        """A snapshot of the health counters."""
        with self._lock:
            h = Health(**{**self._health.__dict__, "extra": dict(self._health.extra)})
        h.cpu_s = self._loops.cpu_seconds()
        return h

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
