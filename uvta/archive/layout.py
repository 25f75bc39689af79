"""Where episodes live: `<root>/<task>/<YYYYmmdd>/<episode-id>.mcap`, and finding them again."""

from __future__ import annotations

import datetime as dt
import secrets
from collections.abc import Iterator
from pathlib import Path

from uvta.archive.writer import is_being_written, is_finished

#: Files beside episodes that are not episodes: kept originals, discards, a repair under way.
SKIPPED_SUFFIXES = (".unfinished", ".discarded", ".repairing")


def episode_path(root: Path, task: str, now: dt.datetime) -> tuple[str, Path]:
    """A new episode's id (start time and 4 random hex digits) and its file under `root`."""
    episode_id = f"{now:%Y%m%dT%H%M%S}_{secrets.token_hex(2)}"
    return episode_id, Path(root) / task / f"{now:%Y%m%d}" / f"{episode_id}.mcap"


def find_episodes(root: Path | str) -> list[Path]:
    """Episode files under `root` (or `root` itself), sorted; unfinished/discarded skipped."""
    root = Path(root)
    if root.is_file():
        return [root]
    return sorted(
        p
        for p in root.rglob("*.mcap")
        if p.is_file() and not p.name.startswith(".") and not p.name.endswith(SKIPPED_SUFFIXES)
    )


def find_unfinished(root: Path) -> Iterator[Path]:
    """Episode files under `root` whose recorder died before finishing them."""
    for path in sorted(Path(root).rglob("*.mcap")):
        if not is_finished(path) and not is_being_written(path):
            yield path
