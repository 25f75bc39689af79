"""uvta-repair on a real unfinished episode: a copy of a file taken while it was recorded."""

import shutil
from pathlib import Path

from uvta.archive.repair_cli import main
from uvta.archive.schema import FsrSample
from uvta.archive.writer import EpisodeFileConfig, EpisodeWriter, is_finished


def _unfinished_copy(tmp_path: Path) -> Path:
    live = tmp_path / "live.mcap"
    w = EpisodeWriter(live, EpisodeFileConfig(flush_interval_s=0.0))
    for i in range(200):
        w.write("/tactile/fsr", FsrSample(seq=i, counts=[i] * 20), i, i)
    w.maybe_flush()
    arch = tmp_path / "archive" / "t" / "20261214"
    arch.mkdir(parents=True)
    copy = arch / "ep.mcap"
    shutil.copyfile(live, copy)  # what a SIGKILL would leave: chunks, no summary
    w.close()
    return copy


def test_repairs_what_it_finds_in_a_folder(tmp_path: Path, capsys) -> None:
    copy = _unfinished_copy(tmp_path)
    assert not is_finished(copy)
    assert main([str(tmp_path / "archive")]) == 0
    out = capsys.readouterr().out
    assert "repaired, 200 messages" in out
    assert is_finished(copy)
    assert (copy.parent / "ep.mcap.unfinished").exists()
    assert main([str(tmp_path / "archive")]) == 0
    assert "no unfinished episodes found" in capsys.readouterr().out


def test_a_complete_file_is_left_alone_and_a_missing_one_is_an_error(tmp_path, capsys) -> None:
    done = tmp_path / "done.mcap"
    EpisodeWriter(done).close()
    assert main([str(done)]) == 0
    assert "already complete" in capsys.readouterr().out
    assert main([str(tmp_path / "nope.mcap")]) == 2
    assert "no such file or folder" in capsys.readouterr().err
