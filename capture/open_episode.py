"""The episode file being recorded and what the recorder knows about it.

Besides the writer, it holds each stream's counts, the episode's fault windows and, for
salvage, the counts the file held at each durable offset: when a write fails (a full disk),
the file is finished with what reached the disk and its summary counts only that.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass, field

from uvta.archive.durable import DurableCounts
from uvta.archive.writer import EpisodeWriteError, EpisodeWriter
from uvta.capture.diagnostics import EpisodeDiagnostics
from uvta.capture.faults import Faults
from uvta.capture.summary import EpisodeSummary, StreamStats, build_summary
from uvta.drivers.base import Device, Health

log = logging.getLogger(__name__)


@dataclass
class OpenEpisode:
    """One open episode file (owned by the recorder's writer thread)."""

    writer: EpisodeWriter
    start_ns: int
    health_at_start: dict[str, Health]
    diagnostics: EpisodeDiagnostics
    streams: dict[str, StreamStats] = field(default_factory=lambda: defaultdict(StreamStats))
    problems: list[str] = field(default_factory=list)
    error: str = ""
    faults: Faults = field(default_factory=Faults)
    # the stream counts the file holds up to each durable offset (for salvage)
    durable: DurableCounts[dict[str, StreamStats]] | None = None
    salvaged: dict[str, StreamStats] | None = None  # what the file kept after a write error

    def summary(self, devices: list[Device]) -> EpisodeSummary:
        """The episode's summary so far; after a write error, of what the file kept."""
        return build_summary(
            self.writer.path,
            self.start_ns,
            self.streams if self.salvaged is None else self.salvaged,
            devices,
            self.health_at_start,
            self.faults.windows,
            self.problems,
            self.error,
        )

    def fail(self, e: EpisodeWriteError, now_ns: int, devices: list[Device]) -> None:
        """A write failed: stop writing, finish the file with what reached the disk, and
        count everything after it as not written (samples arriving later included)."""
        if self.error:
            return
        self.error = str(e)
        log.error("%s: recording to this file stopped", e)
        received = sum(s.samples for s in self.streams.values())
        w = self.faults.recorder(f"file write failed, recording stopped: {e}", now_ns)

        def metadata_at(offset: int) -> dict[str, dict[str, str]]:
            kept = self.durable.at(offset, {}) if self.durable is not None else {}
            self.salvaged = kept
            last = max((s.last_ns or 0 for s in kept.values()), default=0) or self.start_ns
            w.start_ns, w.lost = last, received - sum(s.samples for s in kept.values())
            self.faults.close_all(now_ns)
            return {"uvta.summary": self.summary(devices).as_metadata()}

        try:
            self.writer.salvage(metadata_at)
        except EpisodeWriteError as e2:
            self.problems.append(f"the file could not be finished ({e2}); run uvta-repair on it")
            log.error("%s", e2)
        self.faults.reopen(w, now_ns)  # samples arriving from now on are counted into it


__all__ = ["OpenEpisode"]
