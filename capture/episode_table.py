"""The episode table of `uvta-review --summary` and of the QA pages' index: one row per
episode (task, date, duration, stream rates, drops, flag, calibration, size, problems), every
chunk read and CRC-checked so that damage shows."""

from __future__ import annotations

from pathlib import Path
from typing import TextIO

from uvta.archive.layout import find_episodes
from uvta.archive.reader import ArchiveError, Episode, open_episode


def _rates(ep: Episode) -> tuple[float, dict[str, float]]:
    s = ep.summary
    if s.get("duration_s"):
        duration = float(s["duration_s"])
        counts = {k[8:]: int(v) for k, v in s.items() if k.startswith("samples.")}
    else:  # a repaired episode has no summary record: count the topics instead
        start, end = ep.time_range()
        duration = (end - start) / 1e9
        counts = {t: i.count for t, i in ep.topics().items() if t != "/diagnostics"}
    return duration, {k: n / duration if duration > 0 else 0.0 for k, n in sorted(counts.items())}


def _damage(ep: Episode) -> str:
    """Why some of the episode's messages cannot be read (every chunk is read and
    CRC-checked), or "" when all can."""
    try:
        for _ in ep.messages(decode=False):
            pass
    except ArchiveError as e:
        return damage_line(e)
    return ""


def damage_line(e: ArchiveError) -> str:
    """What the table says of an episode whose messages cannot all be read."""
    return f"{e}; run uvta-repair on it to keep every intact chunk"


def summary_rows(root: Path) -> list[list[str]]:
    """One row per episode under `root`: the columns of `uvta-review --summary`."""
    return [summary_row(path) for path in find_episodes(root)]


def summary_row(path: Path, damage: str | None = None) -> list[str]:
    """One episode's row of `uvta-review --summary`, then its problems (or why it is unreadable).
    `damage`: what `_damage` says, from a caller that has just read every message itself."""
    size = f"{path.stat().st_size / 1e6:.1f} MB"
    try:
        ep = open_episode(path)
    except ArchiveError as e:
        return [path.stem, "-", "-", "-", "-", "-", "UNREADABLE", "-", size, str(e)]
    damage = _damage(ep) if damage is None else damage
    s, cal = ep.session, ep.calibration
    duration, rates = _rates(ep)
    streams = ", ".join(f"{k} {v:.0f}" for k, v in rates.items())
    drops = {k[6:]: int(v) for k, v in ep.summary.items() if k.startswith("drops.")}
    lost = ", ".join(f"{k} {n}" for k, n in sorted(drops.items()) if n) or "0"
    if not ep.summary:
        flag = "repaired" if "uvta.repair" in ep.metadata else "?"
    else:
        flag = "DEGRADED" if ep.summary.get("degraded") == "true" else "ok"
    if damage:
        flag = "DAMAGED"
    cal_id = cal.get("calibration_id") or s.get("calibration_id") or "uncalibrated"
    date = s.get("start_time", "")[:16].replace("T", " ")
    row = [path.stem, s.get("task", "?"), date, f"{duration:.1f} s", streams, lost, flag]
    problems = damage or ep.summary.get("problems", "")
    return [*row, cal_id, size, problems]


HEADER = ["episode", "task", "date", "duration", "streams (Hz)", "drops", "flag", "calibration"]


def print_summary(root: Path, out: TextIO) -> int:
    """Print the table; returns how many episodes it lists."""
    rows = summary_rows(root)
    header = [*HEADER, "size"]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    for r in [header, *rows]:
        out.write("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=False)).rstrip() + "\n")
        if len(r) > len(header) and r[len(header)]:
            out.write(f"    ! {r[len(header)]}\n")  # the problems, or why it cannot be read
    out.write(f"{len(rows)} episode(s) under {root}\n")
    return len(rows)


__all__ = ["HEADER", "damage_line", "print_summary", "summary_row", "summary_rows"]
