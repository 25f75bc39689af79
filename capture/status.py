"""What the operator sees in the terminal: a live status line and a per-episode table."""

from __future__ import annotations

import time
from typing import TextIO

from uvta.capture.recorder import Recorder
from uvta.capture.summary import EpisodeSummary


class StatusLine:
    """One line of per-device rate and drops, rewritten in place about once a second.

    While recording, the drops are the open episode's, counted as its table will count them;
    between episodes, the driver's count since the rig started.
    """

    def __init__(self, out: TextIO, interval_s: float = 1.0) -> None:
        self.out = out
        self.interval_s = interval_s
        self._tty = hasattr(out, "isatty") and out.isatty()
        self._last = 0.0
        self._prev: dict[str, tuple[float, int]] = {}
        self._shown = False

    def update(self, rec: Recorder) -> None:
        """Refresh the line when the interval has passed."""
        now = time.monotonic()
        if now - self._last < self.interval_s:
            return
        self._last = now
        line = self.line(rec, now)
        if self._tty:
            self.out.write("\r\x1b[2K" + line)
            self._shown = True
        elif rec.recording and int(now) % 5 == 0:  # logs: a line every ~5 s
            self.out.write(line + "\n")
        self.out.flush()

    def line(self, rec: Recorder, now: float) -> str:
        """The line's text as of `now` (time.monotonic()); rates since the previous call."""
        parts = []
        episode = rec.episode_drops()
        for d in rec.devices:
            h = d.health()
            t0, n0 = self._prev.get(d.stream, (now, h.received))
            rate = (h.received - n0) / (now - t0) if now > t0 else 0.0
            self._prev[d.stream] = (now, h.received)
            flag = "" if h.state == "running" else f" {h.state.upper()}"
            drops = episode.get(d.stream, h.dropped)
            parts.append(f"{d.stream} {rate:5.0f}/s drop {drops}{flag}")
        return ("REC " if rec.recording else "idle ") + " | ".join(parts)

    def clear(self) -> None:
        """End the in-place line before other output."""
        if self._shown:
            self.out.write("\r\x1b[2K")
            self.out.flush()
            self._shown = False


def _size(n: int) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000  # type: ignore[assignment]
    return f"{n} B"


def _episode_start_ns(s: EpisodeSummary) -> int:
    """The episode's start (epoch ns) as its fault windows' times are measured from."""
    return s.started_ns or min(w.start_ns for w in s.faults)


def print_summary(s: EpisodeSummary, out: TextIO) -> None:
    """The per-episode table: duration, samples and drops per stream, the fault windows
    (what was lost, when, how many samples), problems and file size."""
    flag = "DEGRADED" if s.degraded else "ok"
    out.write(f"\nepisode {s.path}  {s.duration_s:.1f} s  {_size(s.file_bytes)}  {flag}\n")
    out.write(f"  {'stream':<20}{'samples':>10}{'rate/s':>10}\n")
    for name, st in sorted(s.streams.items()):
        out.write(f"  {name:<20}{st.samples:>10}{s.rate(name):>10.1f}\n")
    out.write(f"  {'device':<20}{'lost':>10}\n")
    for name, n in sorted(s.drops.items()):
        out.write(f"  {name:<20}{n:>10}\n")
    if s.faults:
        start = _episode_start_ns(s)
        out.write(f"  {'fault window':<20}{'from s':>9}{'to s':>9}{'lost':>8}  what\n")
        for w in s.faults:
            t0, t1 = (w.start_ns - start) / 1e9, (w.end_ns - start) / 1e9
            what = w.message or w.state or w.kind
            out.write(f"  {w.stream:<20}{t0:>9.2f}{t1:>9.2f}{w.lost:>8}  {what}\n")
    for p in s.problems:
        out.write(f"  ! {p}\n")
    if s.write_error:
        out.write(f"  ! file: {s.write_error}\n")
    out.flush()
