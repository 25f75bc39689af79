"""What a recording lost, when and why: fault windows and the per-stream gap watch.

The recorder's writer thread owns one `Faults` book per episode. A window opens when a stream
stops delivering (a gap in its sequence numbers, or silence) or a device reports trouble, is
widened while the trouble lasts and closes when samples flow again; nearby losses of one
stream merge. Windows go to `/diagnostics` as they change and into the episode summary.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from uvta.archive.schema import FaultWindowMsg, set_time

MERGE_NS = 500_000_000  # losses of one stream closer than this are one fault window
SILENCE_NS = 250_000_000  # no sample for this long (and 10 periods) is a loss of data
DEVICE_FAULT_NS = 500_000_000  # a device unwell this long degrades the episode


@dataclass
class FaultWindow:
    """One stretch of an episode in which data went missing or a device was unwell.

    kind "samples": a sample stream had gaps (`lost` samples by its sequence numbers) or went
    silent; times are the capture times of the samples either side (epoch ns). kind "device":
    the device reported a state other than running, or a problem message while running (bus
    error frames, a truncated JPEG). kind "recorder": the recorder itself could not write what
    it received (disk full, fell behind).
    """

    id: int
    stream: str
    kind: str
    start_ns: int
    end_ns: int
    lost: int = 0
    state: str = ""
    message: str = ""
    corrupt: int = 0
    open: bool = True
    dirty: bool = field(default=True, repr=False, compare=False)

    @property
    def duration_s(self) -> float:
        return max(0, self.end_ns - self.start_ns) / 1e9

    def degrades(self) -> bool:
        """Whether data is missing because of it."""
        if self.kind != "device":
            return True
        if self.state == "running":  # a device note (bus errors, a bad frame): no data missing
            return False
        return self.open or self.end_ns - self.start_ns >= DEVICE_FAULT_NS

    def line(self, episode_start_ns: int) -> str:
        """One line for the summary: what, when (from the episode start), how many."""
        when = f"{self.duration_s:.2f} s from +{(self.start_ns - episode_start_ns) / 1e9:.2f} s"
        why = f" ({self.message})" if self.message else ""
        if self.kind == "samples":
            what = f"{self.lost} samples lost" if self.lost else "no samples"
            corrupt = f", {self.corrupt} corrupt frames" if self.corrupt else ""
            return f"{self.stream}: {what} in {when}{corrupt}{why}"
        if self.kind == "device":
            return f"{self.stream}: {self.state} for {when}{why}"
        return f"{self.stream}: {self.message} ({self.lost} samples not written, {when})"

    def as_dict(self) -> dict[str, Any]:
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in ("dirty", "open")}

    def to_message(self) -> Any:
        m = FaultWindowMsg(
            id=self.id,
            stream=self.stream,
            kind=self.kind,
            lost=self.lost,
            state=self.state,
            message=self.message,
            corrupt=self.corrupt,
            open=self.open,
        )
        set_time(m.start, self.start_ns)
        set_time(m.end, self.end_ns)
        return m


class StreamWatch:
    """Sequence and capture-time continuity of one sample stream."""

    __slots__ = ("arrival", "capture", "period", "seq")

    def __init__(self) -> None:
        self.seq: int | None = None
        self.capture = 0  # epoch ns of the newest sample
        self.arrival = 0  # host arrival of the last sample seen (monotonic ns)
        self.period: float | None = None  # typical capture interval, ns

    def update(self, seq: int, capture: int) -> tuple[int, int] | None:
        """(samples missing before this one, capture time of the one before) on a loss."""
        if self.seq is None:
            self.seq, self.capture = seq, capture
            return None
        if seq <= self.seq:  # repeated or out of order: no loss, no progress
            return None
        gap, dt, before = seq - self.seq - 1, capture - self.capture, self.capture
        if not gap and 0 < dt < 1e9:
            self.period = dt if self.period is None else 0.98 * self.period + 0.02 * dt
        self.seq, self.capture = seq, max(capture, self.capture)
        return (gap, before) if gap > 0 or dt > self.silence_ns else None

    @property
    def silence_ns(self) -> float:
        """A pause longer than this is a loss of data, not jitter."""
        return max(SILENCE_NS, 10 * (self.period or 0))


class Faults:
    """The fault windows of one episode."""

    def __init__(self) -> None:
        self.windows: list[FaultWindow] = []
        self._open: dict[tuple[str, str], FaultWindow] = {}

    def _new(self, stream: str, kind: str, start: int, end: int, **kw: Any) -> FaultWindow:
        w = FaultWindow(len(self.windows) + 1, stream, kind, start, end, **kw)
        self.windows.append(w)
        self._open[(kind, stream)] = w
        return w

    def samples(self, stream: str, lost: int, start: int, end: int, message: str) -> None:
        w = self._open.get(("samples", stream))
        if w is not None and start - w.end_ns <= MERGE_NS:
            w.end_ns, w.lost, w.dirty = max(w.end_ns, end), w.lost + lost, True
            w.message = w.message or message
            return
        if w is not None:
            self.close(w, w.end_ns)
        self._new(stream, "samples", start, end, lost=lost, message=message)

    def device(self, stream: str, state: str, message: str, now: int) -> None:
        w = self._open.get(("device", stream))
        if w is None:
            self._new(stream, "device", now, now, state=state, message=message)
            return
        w.end_ns, w.dirty = now, True
        w.message = w.message or message
        if _STATE_RANK.get(state, 1) > _STATE_RANK.get(w.state, 1):
            w.state = state

    def recorder(self, message: str, now: int, lost: int = 0) -> FaultWindow:
        return self._new("recorder", "recorder", now, now, message=message, lost=lost)

    def get(self, kind: str, stream: str) -> FaultWindow | None:
        return self._open.get((kind, stream))

    def close(self, w: FaultWindow, end: int) -> None:
        if self._open.get((w.kind, w.stream)) is w:
            del self._open[(w.kind, w.stream)]
        w.end_ns, w.open, w.dirty = max(w.end_ns, end), False, True

    def reopen(self, w: FaultWindow, now: int) -> None:
        w.open, w.end_ns, w.dirty = True, max(w.end_ns, now), True
        self._open[(w.kind, w.stream)] = w

    def close_all(self, end: int) -> None:
        for w in list(self._open.values()):
            self.close(w, w.end_ns if w.kind == "samples" else end)

    def open_windows(self) -> list[FaultWindow]:
        return list(self._open.values())

    def take_dirty(self) -> list[FaultWindow]:
        out = [w for w in self.windows if w.dirty]
        for w in out:
            w.dirty = False
        return out


_STATE_RANK = {"running": 0, "degraded": 1, "reconnecting": 2, "stopped": 2, "failed": 3}
