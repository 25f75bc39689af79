"""uvta-review never destroys data and says every mistake in one line: --save never writes
over an episode (the one reviewed or another), a folder it cannot write is named, --summary
on a file says what it wants and flags a damaged episode, --url to a dead port fails fast."""

from __future__ import annotations

import io
import socket
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from uvta.archive.schema import FsrSample
from uvta.archive.topics import FSR
from uvta.archive.writer import EpisodeFileConfig, EpisodeWriter
from uvta.capture import review


def _episode(path: Path, n: int = 2000) -> bytes:
    path.parent.mkdir(parents=True, exist_ok=True)
    w = EpisodeWriter(path, EpisodeFileConfig(flush_interval_s=3600.0, chunk_size=8192))
    w.add_metadata("uvta.session", {"task": "t", "episode_id": path.stem})
    for i in range(n):
        w.write(FSR, FsrSample(seq=i, counts=[i % 4096] * 20), 10**18 + i, 10**18 + i)
    w.close()
    return path.read_bytes()


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("uvta-review: "), err
    return lines[0]


def test_save_onto_the_reviewed_episode_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ep = tmp_path / "a.mcap"
    before = _episode(ep)
    assert review.main([str(ep), "--save", str(ep)]) == 2
    assert "being reviewed" in _one_line(capsys.readouterr().err)
    assert ep.read_bytes() == before


@pytest.mark.parametrize("force", [False, True])
def test_save_onto_another_episode_is_refused(
    force: bool, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    _episode(a)
    before = _episode(b)
    assert review.main([str(a), "--save", str(b), *(["--force"] if force else [])]) == 2
    assert str(b) in _one_line(capsys.readouterr().err)
    assert b.read_bytes() == before


def test_an_mcap_named_rrd_is_replaced_only_with_force(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a, disguised = tmp_path / "a.mcap", tmp_path / "b.rrd"
    _episode(a)
    before = _episode(disguised)
    assert review.main([str(a), "--save", str(disguised)]) == 2
    assert "--force" in _one_line(capsys.readouterr().err)
    assert disguised.read_bytes() == before
    assert review.main([str(a), "--save", str(disguised), "--force"]) == 0
    assert disguised.read_bytes()[:4] == b"RRF2"  # now a Rerun recording


def test_save_where_nothing_can_be_written_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = tmp_path / "a.mcap"
    _episode(a)
    assert review.main([str(a), "--save", "/proc/x.rrd"]) == 2
    assert "cannot write in /proc" in _one_line(capsys.readouterr().err)


def test_summary_of_a_file_says_it_lists_a_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = tmp_path / "a.mcap"
    _episode(a)
    assert review.main(["--summary", str(a)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "is a file" in line and f"uvta-review {a}" in line


def test_summary_flags_an_episode_with_a_damaged_chunk(tmp_path: Path) -> None:
    root = tmp_path / "archive"
    good, bad = root / "t" / "20260101" / "good.mcap", root / "t" / "20260101" / "bad.mcap"
    _episode(good)
    _episode(bad)
    with open(bad, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) > 4
    c = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[2]
    with open(bad, "r+b") as f:  # 64 zeroed bytes inside a chunk in the middle
        f.seek(c.chunk_start_offset + c.chunk_length // 2)
        f.write(bytes(64))
    buf = io.StringIO()
    assert review.run(review.build_parser().parse_args(["--summary", str(root)]), buf) == 0
    out = buf.getvalue()
    rows = {line.split()[0]: line for line in out.splitlines() if line.startswith(("good", "bad"))}
    assert "DAMAGED" in rows["bad"] and "DAMAGED" not in rows["good"], out
    assert "uvta-repair" in out


def test_url_to_a_port_without_a_viewer_fails_at_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    a = tmp_path / "a.mcap"
    _episode(a)
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t = time.monotonic()
    assert review.main([str(a), "--url", f"rerun+http://127.0.0.1:{port}/proxy"]) == 2
    assert time.monotonic() - t < 5.0
    assert "no viewer answers" in _one_line(capsys.readouterr().err)
