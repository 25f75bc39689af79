"""Damaged episode files, fuzzed: cut anywhere, bits flipped anywhere, bytes overwritten.

Whatever the damage, `open_episode` and reading every message and attachment either work
(the damage hit bytes nobody reads) or raise one `ArchiveError` line naming the file: never
another exception. (The named cases, a cut file, a CRC failure, a wrong schema, a foreign
file, are in test_archive.py.)
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_reader import write_episode

from uvta.archive.reader import ArchiveError, open_episode


@pytest.fixture(scope="module")
def episode(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = tmp_path_factory.mktemp("damage") / "ep.mcap"
    write_episode(path, seconds=0.5)
    return path.read_bytes()


def read_all(path: Path) -> None:
    ep = open_episode(path)
    for _ in ep.messages():
        pass
    ep.attachments()


damage = st.one_of(
    st.tuples(st.just("cut"), st.floats(0.0, 0.999), st.just(0)),
    st.tuples(st.just("flip"), st.floats(0.0, 0.999), st.integers(0, 7)),
    st.tuples(st.just("smear"), st.floats(0.0, 0.999), st.integers(1, 64)),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(damage, min_size=1, max_size=3))
def test_any_damage_reads_or_gives_one_line_naming_the_file(episode: bytes, hits) -> None:
    data = bytearray(episode)
    for kind, where, arg in hits:
        at = int(where * len(data))
        if kind == "cut":
            del data[at:]
        elif kind == "flip":
            data[at] ^= 1 << arg
        else:
            data[at : at + arg] = bytes((b * 7 + 13) & 0xFF for b in data[at : at + arg])
        if not data:
            break
    folder = Path(tempfile.mkdtemp(prefix="damaged-"))
    try:
        path = folder / "damaged.mcap"
        path.write_bytes(bytes(data))
        try:
            read_all(path)
        except ArchiveError as e:
            assert str(path) in str(e) and "\n" not in str(e), str(e)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def test_a_damaged_schema_in_the_summary_names_the_file(episode: bytes, tmp_path: Path) -> None:
    data = bytearray(episode)
    at = data.rfind(b"\x12\x0fgoogle.protobuf") + len(b"\x12\x0fgoogle")
    data[at] ^= 1  # "google.protobuf" -> "google/protobuf": the schema no longer resolves
    path = tmp_path / "schema.mcap"
    path.write_bytes(bytes(data))
    with pytest.raises(ArchiveError, match=str(path)):
        read_all(path)
