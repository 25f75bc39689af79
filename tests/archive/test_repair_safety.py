"""uvta-repair never makes things worse: a file that is not MCAP is refused and left alone, a
damaged chunk in the middle of a finished file is skipped while every intact chunk around it
is kept, and a repair that runs out of disk leaves the original and no temporary file."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from uvta.archive.reader import ArchiveError, open_episode
from uvta.archive.repair_cli import main
from uvta.archive.schema import FsrSample
from uvta.archive.topics import FSR
from uvta.archive.writer import EpisodeFileConfig, EpisodeWriter, is_finished

N = 3000  # messages, seq = log time = i
CHUNK = 8192  # bytes of messages per chunk: a few dozen chunks

# The first bytes of a PNG file (signature and IHDR of a 1x1 image, from the PNG spec).
PNG = bytes.fromhex(
    "89504e470d0a1a0a0000000d49484452000000010000000108060000001f15c489"
    "0000000d4944415478da63f8cfc0f01f0005000201a5f6455c0000000049454e44ae426082"
)


def _episode(path: Path) -> None:
    w = EpisodeWriter(path, EpisodeFileConfig(flush_interval_s=3600.0, chunk_size=CHUNK))
    w.add_metadata("uvta.session", {"task": "t", "episode_id": path.stem})
    for i in range(N):
        w.write(FSR, FsrSample(seq=i, counts=[(i * 7 + k) % 4096 for k in range(20)]), i, i)
    w.close()


@pytest.mark.parametrize("kind", ["png", "random", "empty"])
def test_a_file_that_is_not_mcap_is_refused_and_nothing_is_written(
    kind: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = {
        "png": PNG,
        "random": np.random.default_rng(5).bytes(4096),
        "empty": b"",
    }[kind]
    path = tmp_path / "ep.mcap"
    path.write_bytes(data)
    assert main([str(path)]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and str(path) in err, err
    assert "Traceback" not in err and "repaired" not in err
    assert path.read_bytes() == data
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep.mcap"]


def _damage_a_middle_chunk(path: Path, which: str = "middle") -> tuple[int, int]:
    """Zero 64 bytes inside the compressed data of the middle (or first) chunk; returns the
    log-time range (first, last) that chunk held, as the file's own chunk index says."""
    with open(path, "rb") as f:
        chunks = sorted(
            make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset
        )  # type: ignore[union-attr]
    c = chunks[len(chunks) // 2 if which == "middle" else 0]
    at = c.chunk_start_offset + c.chunk_length // 2
    with open(path, "r+b") as f:
        f.seek(at)
        f.write(bytes(64))
    return c.message_start_time, c.message_end_time


@pytest.mark.parametrize("which", ["middle", "first"])  # the first holds the channel record
def test_a_damaged_chunk_is_skipped_and_every_intact_one_kept(
    which: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "ep.mcap"
    _episode(path)
    first, last = _damage_a_middle_chunk(path, which)
    assert last - first + 1 > 20
    with pytest.raises(ArchiveError, match="damaged"):
        list(open_episode(path).messages())
    assert main([str(path)]) == 0
    out = capsys.readouterr().out
    assert "repaired" in out and "1 damaged chunk" in out, out
    assert is_finished(path) and (tmp_path / "ep.mcap.unfinished").exists()
    ep = open_episode(path)
    seqs = [m.message.seq for m in ep.messages([FSR])]  # reads through: nothing damaged left
    expected = [i for i in range(N) if not first <= i <= last]
    assert seqs == expected
    assert ep.metadata["uvta.repair"]["damaged_chunks"] == "1"
    assert ep.session["task"] == "t"


def test_an_intact_finished_file_is_left_alone(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "ep.mcap"
    _episode(path)
    before = path.read_bytes()
    assert main([str(path)]) == 0
    assert "already complete" in capsys.readouterr().out
    assert path.read_bytes() == before


_LIMITED = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG from write(), as ENOSPC on a full disk
resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
from uvta.archive.repair_cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_a_repair_that_runs_out_of_disk_leaves_the_original_and_no_temporary(
    tmp_path: Path,
) -> None:
    path = tmp_path / "ep.mcap"
    _episode(path)
    _damage_a_middle_chunk(path)
    before = path.read_bytes()
    limit = len(before) // 3  # the repaired copy cannot be written whole
    cmd = [sys.executable, "-c", _LIMITED.format(limit=limit), str(path)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=dict(os.environ))
    assert done.returncode == 1, done.stderr
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert str(path) in done.stderr and "left as it was" in done.stderr, done.stderr
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep.mcap"]
