"""Test fixtures shared across the test folders (here at the root: a tests/conftest.py would put
tests/ on sys.path, where tests/ik would shadow the ik package)."""

from collections import Counter
from collections.abc import Callable
from pathlib import Path

import pytest

RrdRows = Callable[[Path], tuple[Counter, dict[str, tuple[int, int]]]]


@pytest.fixture
def rrd_rows() -> RrdRows:
    """Temporal rows per entity of an .rrd file and their capture-time range, as Rerun reads it."""
    import rerun as rr
    from uvta.capture.rerun_log import TIMELINE

    def read(rrd: Path) -> tuple[Counter, dict[str, tuple[int, int]]]:
        rows: Counter = Counter()
        span: dict[str, tuple[int, int]] = {}
        for chunk in rr.chunk.RrdReader(rrd).stream().to_chunks():
            if chunk.is_static or TIMELINE not in chunk.timeline_names:
                continue
            rows[chunk.entity_path] += chunk.num_rows
            t = chunk.to_record_batch().column(TIMELINE).cast("int64").to_numpy()
            lo, hi = span.get(chunk.entity_path, (t.min(), t.max()))
            span[chunk.entity_path] = (int(min(lo, t.min())), int(max(hi, t.max())))
        return rows, span

    return read
