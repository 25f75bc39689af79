"""Salvage bookkeeping: the counts `DurableCounts` gives for the offset a salvaged file ends
at are what the file, read back by the archive reader, holds."""

from __future__ import annotations

from pathlib import Path

from uvta.archive.durable import KEEP, DurableCounts
from uvta.archive.reader import open_episode
from uvta.archive.schema import FsrSample, set_time
from uvta.archive.topics import FSR
from uvta.archive.writer import EpisodeFileConfig, EpisodeWriter

T0 = 1_800_000_000_000_000_000


def _write(w: EpisodeWriter, seq: int) -> None:
    m = FsrSample(seq=seq, device_time_ns=seq, counts=[seq % 4096] * 20)
    set_time(m.timestamp, T0 + seq)
    w.write(FSR, m, T0 + seq, T0 + seq)


def test_salvaged_counts_are_what_the_file_kept(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    w = EpisodeWriter(path, EpisodeFileConfig(flush_interval_s=3600.0))
    w.add_metadata("uvta.session", {"task": "t"})
    written = {"fsr": 0}
    ledger = DurableCounts(w, lambda: dict(written))
    for seq in range(300):
        _write(w, seq)
        written["fsr"] += 1
        if seq % 50 == 49:
            w.config = EpisodeFileConfig(flush_interval_s=0.0)  # durable now
            w.maybe_flush()
            w.config = EpisodeFileConfig(flush_interval_s=3600.0)
    for seq in range(300, 330):  # written but never made durable: salvage cuts them off
        _write(w, seq)
        written["fsr"] += 1
    kept: dict[str, int] = {}

    def metadata_at(offset: int) -> dict[str, dict[str, str]]:
        kept.update(ledger.at(offset, {}))
        return {"uvta.summary": {"samples": str(kept.get("fsr", 0))}}

    w.salvage(metadata_at)
    ep = open_episode(path)
    assert kept == {"fsr": 300}
    assert len(list(ep.messages([FSR], decode=False))) == 300
    assert ep.summary["samples"] == "300"


def test_only_the_last_offsets_are_kept(tmp_path: Path) -> None:
    w = EpisodeWriter(tmp_path / "ep.mcap", EpisodeFileConfig(flush_interval_s=0.0))
    n = {"fsr": 0}
    ledger = DurableCounts(w, lambda: dict(n))
    offsets = []
    for seq in range(KEEP + 5):
        n["fsr"] += 1  # counted first, as the recorder does: a write may make it durable
        _write(w, seq)
        w.maybe_flush()
        offsets.append(w.durable[-1])
    assert ledger.at(offsets[0], {"gone": 1}) == {"gone": 1}
    assert ledger.at(offsets[-1], {}) == {"fsr": KEEP + 5}
    w.close()
