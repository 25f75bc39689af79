"""The terminal guide of the exo and FSR calibrations, and where their samples come from.

A guide shows one step at a time ("hold the hand flat"), waits for Enter, records a few
seconds from a `WindowSource`, checks the recording (held still?) and asks again when it is
not good. Input and output are plain callables, so a test drives the guide with a script.
Sources: a live driver (`DeviceSource`), or time windows of a recorded episode
(`EpisodeWindows`, no prompts: the operator named the windows on the command line).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from uvta.rig_calibration import CalibrationError


@dataclass(frozen=True)
class Step:
    """One thing the operator does before a recording window."""

    name: str
    instruction: str


class WindowSource(Protocol):
    """Gives the samples (n, channels) of one step's recording window."""

    interactive: bool

    def capture(self, step: str, seconds: float) -> np.ndarray: ...


class DeviceSource:
    """Samples from a running driver (`uvta.drivers.base.Device`), `extract` picks the values."""

    interactive = True

    def __init__(self, device: Any, extract: Callable[[Any], np.ndarray]) -> None:
        self._device, self._extract = device, extract
        self._lock = threading.Lock()
        self._rows: list[np.ndarray] | None = None
        device.start(self._sink)

    def _sink(self, sample: Any) -> None:
        with self._lock:
            if self._rows is not None:
                self._rows.append(self._extract(sample.payload))

    def capture(self, step: str, seconds: float) -> np.ndarray:
        """Record for `seconds` from now."""
        with self._lock:
            self._rows = []
        time.sleep(seconds)
        with self._lock:
            rows, self._rows = self._rows or [], None
        return np.array(rows)

    def close(self) -> None:
        """Stop the driver."""
        self._device.stop()


class EpisodeWindows:
    """Samples of an episode stream inside named windows (s from the stream's first sample)."""

    interactive = False

    def __init__(
        self, t_ns: np.ndarray, values: np.ndarray, windows: dict[str, tuple[float, float | None]]
    ) -> None:
        self._t = (np.asarray(t_ns) - np.asarray(t_ns)[0]) / 1e9 if len(t_ns) else np.zeros(0)
        self._values, self._windows = np.asarray(values), windows

    def capture(self, step: str, seconds: float) -> np.ndarray:
        """The samples of `step`'s window (its start plus `seconds` unless an end is given)."""
        if step not in self._windows:
            raise CalibrationError(f"no --at {step}=SECONDS: say when the episode shows '{step}'")
        start, end = self._windows[step]
        end = start + seconds if end is None else end
        keep = (self._t >= start) & (self._t < end)
        return self._values[keep]


def parse_windows(
    items: list[str], steps: list[str] | None = None
) -> dict[str, tuple[float, float | None]]:
    """`NAME=START` or `NAME=START:END` (seconds) items of --at.

    With `steps`, a name that is no step, and every step without a window, are refused in
    one error.
    """
    out: dict[str, tuple[float, float | None]] = {}
    for item in items:
        name, _, when = item.partition("=")
        start, _, end = when.partition(":")
        try:
            window = (float(start), float(end) if end else None)
        except ValueError:
            raise CalibrationError(
                f"--at {item!r}: expected NAME=SECONDS or NAME=START:END, e.g. flat=2.5"
            ) from None
        if not (0 <= window[0] < 1e6) or (
            window[1] is not None and not window[0] < window[1] < 1e6
        ):
            raise CalibrationError(
                f"--at {item!r}: give seconds from 0, with END after START, e.g. flat=2.5:4"
            )
        out[name.strip()] = window
    if steps is not None:
        unknown = [n for n in out if n not in steps]
        if unknown:
            raise CalibrationError(
                f"--at {', '.join(unknown)}: not a step here; the steps are {', '.join(steps)}"
            )
        missing = [n for n in steps if n not in out]
        if missing:
            given = " ".join(f"--at {n}=SECONDS" for n in missing)
            raise CalibrationError(f"no {given}: say when the episode shows each step")
    return out


Check = Callable[[np.ndarray], str | None]  # a problem with a recording, or None


def run_steps(
    steps: list[Step],
    source: WindowSource,
    seconds: float,
    check: Check,
    ask: Callable[[str], str] = input,
    say: Callable[[str], None] = print,
    tries: int = 3,
) -> dict[str, np.ndarray]:
    """Record every step (after Enter when interactive); 'q' quits, 's' skips a step."""
    out: dict[str, np.ndarray] = {}
    for k, step in enumerate(steps, start=1):
        for attempt in range(1, tries + 1):
            if source.interactive:
                answer = (
                    ask(
                        f"[{k}/{len(steps)}] {step.name}: {step.instruction}. "
                        f"Enter to record {seconds:g} s (s skips, q quits): "
                    )
                    .strip()
                    .lower()
                )
                if answer == "q":
                    raise CalibrationError("calibration stopped at the operator's request")
                if answer == "s":
                    say(f"  skipped {step.name}")
                    break
            data = source.capture(step.name, seconds)
            problem = "no samples arrived" if len(data) == 0 else check(data)
            if problem is None:
                out[step.name] = data
                say(f"  {step.name}: {len(data)} samples")
                break
            if not source.interactive or attempt == tries:
                raise CalibrationError(f"{step.name}: {problem}")
            say(f"  {step.name}: {problem}; once more")
    return out
