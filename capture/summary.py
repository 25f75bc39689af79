"""The episode's table row: what each stream put into the file, what each device lost, what
went wrong. Built by the recorder when an episode closes, stored as the file's `uvta.summary`
metadata and printed by `uvta.capture.status`."""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path

from uvta.capture.faults import FaultWindow
from uvta.drivers.base import Device, Health


@dataclass
class StreamStats:
    """What one stream put into the current episode."""

    samples: int = 0
    first_ns: int | None = None  # capture times, epoch ns
    last_ns: int | None = None


@dataclass
class EpisodeSummary:
    """The per-episode table row, also stored as the file's `uvta.summary` metadata.

    `duration_s` is the recorded span (first to last capture time written), so that rates
    are samples over the time they cover, however long the writer took to close the file.
    """

    path: Path
    duration_s: float
    streams: dict[str, StreamStats]
    drops: dict[str, int]  # per device: samples the device sent that never arrived
    problems: list[str]  # one line each: what went wrong and where
    degraded: bool
    file_bytes: int
    write_error: str = ""
    faults: list[FaultWindow] = field(default_factory=list)  # what was lost, when, how much
    # epoch ns the episode starts: when it opened, or the capture time of its first sample
    # if the writer's queue held older ones; fault windows never start before it
    started_ns: int = 0

    def rate(self, stream: str) -> float:
        """Samples per second of one stream over the recorded span."""
        st = self.streams.get(stream)
        return st.samples / self.duration_s if st is not None and self.duration_s > 0 else 0.0

    def as_metadata(self) -> dict[str, str]:
        """Flat string map for the MCAP metadata record."""
        out = {
            "duration_s": f"{self.duration_s:.3f}",
            "degraded": str(self.degraded).lower(),
            "problems": " | ".join(self.problems),
            "start_ns": str(self.started_ns),
        }
        for name, s in self.streams.items():
            out[f"samples.{name}"] = str(s.samples)
        for name, n in self.drops.items():
            out[f"drops.{name}"] = str(n)
        out["faults.count"] = str(len(self.faults))
        out["faults"] = json.dumps([w.as_dict() for w in self.faults], separators=(",", ":"))
        if self.write_error:
            out["write_error"] = self.write_error
        return out


def recorded_span_s(streams: dict[str, StreamStats]) -> float:
    """Seconds from the first to the last capture time any stream wrote (0 with none)."""
    firsts = [s.first_ns for s in streams.values() if s.first_ns is not None]
    lasts = [s.last_ns for s in streams.values() if s.last_ns is not None]
    return (max(lasts) - min(firsts)) / 1e9 if firsts and lasts else 0.0


def clip_windows(windows: list[FaultWindow], start_ns: int, end_ns: int) -> list[FaultWindow]:
    """The windows with their times inside the episode [start_ns, end_ns]; losses are kept.

    A window reaching past either end (a fault before the file opened, or one still open when
    the last sample was written) would otherwise say the episode lasted longer than its span.
    """
    out = []
    for w in windows:
        start = min(max(w.start_ns, start_ns), end_ns)
        end = min(max(w.end_ns, start), end_ns)
        out.append(
            w if (start, end) == (w.start_ns, w.end_ns) else replace(w, start_ns=start, end_ns=end)
        )
    return out


def device_drops(
    devices: list[Device], at_start: dict[str, Health], windows: list[FaultWindow]
) -> dict[str, int]:
    """Per device, the samples lost since the episode started: what the driver counted, or
    the recorder's own gap count of its streams where that is more (the driver's count misses
    drops it saw before the start whose gap still lies inside the file)."""
    out: dict[str, int] = {}
    for d in devices:
        h, h0 = d.health(), at_start.get(d.stream, Health())
        seen = sum(
            w.lost
            for w in windows
            if w.kind == "samples" and (w.stream == d.stream or w.stream.startswith(d.stream + "/"))
        )
        out[d.stream] = max(h.dropped - h0.dropped, seen)
    return out


def device_problems(
    devices: list[Device], at_start: dict[str, Health], drops: dict[str, int]
) -> list[str]:
    """One line per device trouble since the episode started."""
    problems: list[str] = []
    for d in devices:
        h, h0 = d.health(), at_start.get(d.stream, Health())
        if drops.get(d.stream):
            problems.append(f"{d.stream}: {drops[d.stream]} samples lost")
        if h.crc_errors > h0.crc_errors:
            problems.append(f"{d.stream}: {h.crc_errors - h0.crc_errors} corrupt frames")
        if h.reconnects > h0.reconnects:
            problems.append(f"{d.stream}: reconnected {h.reconnects - h0.reconnects}x")
        if h.state not in ("running",):
            problems.append(f"{d.stream}: {h.state}: {h.message}".rstrip(": "))
    return problems


def build_summary(
    path: Path,
    started_ns: int,
    streams: dict[str, StreamStats],
    devices: list[Device],
    at_start: dict[str, Health],
    faults: list[FaultWindow],
    problems: list[str],
    write_error: str = "",
) -> EpisodeSummary:
    """The summary of an episode opened at `started_ns` (epoch ns): `streams` as the file
    holds them, `problems` the recorder's own lines before the fault and device lines."""
    firsts = [st.first_ns for st in streams.values() if st.first_ns is not None]
    started_ns = min([started_ns, *firsts])
    lasts = [st.last_ns for st in streams.values() if st.last_ns is not None]
    faults = clip_windows(faults, started_ns, max([started_ns, *lasts]))
    drops = device_drops(devices, at_start, faults)
    lines = [w.line(started_ns) for w in faults if w.degrades()]
    problems = problems + lines + device_problems(devices, at_start, drops)
    return EpisodeSummary(
        path=path,
        duration_s=recorded_span_s(streams),
        streams=dict(streams),
        drops=drops,
        problems=problems,
        degraded=bool(problems) or any(drops.values()) or bool(write_error),
        file_bytes=0,
        write_error=write_error,
        faults=list(faults),
        started_ns=started_ns,
    )
