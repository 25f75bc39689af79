"""What an episode file held at each durable point: the bookkeeping salvage needs.

`EpisodeWriter` makes the file durable about once a second and, after a write error, cuts it
back to one of its last durable offsets (`EpisodeWriter.salvage`). Whatever the caller counts
while writing (samples per stream) must then be told as it stood at that offset, not as it
stands now: a `DurableCounts` takes a snapshot at each durable offset the writer reports.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Generic, TypeVar

from uvta.archive.writer import EpisodeWriter

T = TypeVar("T")
KEEP = 10  # snapshots kept: salvage goes back at most the writer's few last durable offsets


class DurableCounts(Generic[T]):
    """`snapshot()` (a copy of the counts, taken now) at each durable offset of `writer`,
    the last `KEEP` of them."""

    def __init__(self, writer: EpisodeWriter, snapshot: Callable[[], T]) -> None:
        self._snapshot = snapshot
        self._at: dict[int, T] = {offset: snapshot() for offset in writer.durable[-1:]}
        writer.on_durable = self._durable

    def _durable(self, offset: int) -> None:
        self._at[offset] = self._snapshot()
        while len(self._at) > KEEP:
            del self._at[next(iter(self._at))]

    def at(self, offset: int, default: T) -> T:
        """The counts as they stood when the file was durable at `offset`."""
        return self._at.get(offset, default)
