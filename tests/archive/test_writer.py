"""Episode files: real MCAP written, read back, killed mid-write and repaired."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from uvta.archive.layout import find_unfinished
from uvta.archive.repair import repair_episode
from uvta.archive.schema import CompressedImage, FsrSample, set_time
from uvta.archive.writer import EpisodeFileConfig, EpisodeWriter, is_finished


def read_all(path: Path) -> list[tuple[str, int, int, object]]:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [
            (ch.topic, m.log_time, m.publish_time, msg)
            for _, ch, m, msg in reader.iter_decoded_messages(log_time_order=False)
        ]


def test_round_trip_with_metadata_and_clamped_log_time(tmp_path: Path) -> None:
    path = tmp_path / "t" / "20261214" / "ep.mcap"
    w = EpisodeWriter(path)
    w.add_metadata("uvta.session", {"task": "t", "episode": "ep"})
    for i in range(100):
        m = FsrSample(seq=i, device_time_ns=i * 1000, counts=[i] * 20)
        set_time(m.timestamp, 10_000 + i)
        log = 1_000_000 + i * 10 - (25 if i == 50 else 0)  # one arrival stamped early
        w.write("/tactile/fsr", m, log_time_ns=log, publish_time_ns=10_000 + i)
    img = CompressedImage(frame_id="camera", format="jpeg", data=b"\xff\xd8xx\xff\xd9")
    w.write("/camera/wrist/image", img, 2_000_000, 2_000_000)
    w.close()
    w.close()  # twice is fine
    assert is_finished(path)
    rows = read_all(path)
    fsr = [r for r in rows if r[0] == "/tactile/fsr"]
    assert [r[3].seq for r in fsr] == list(range(100))
    assert [list(r[3].counts) for r in fsr][7] == [7] * 20
    logs = [r[1] for r in rows]
    assert logs == sorted(logs)  # never decreasing
    assert rows[-1][3].data == b"\xff\xd8xx\xff\xd9"
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert meta["uvta.session"]["task"] == "t"


def test_episode_is_never_overwritten(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    EpisodeWriter(path).close()
    with pytest.raises(FileExistsError):
        EpisodeWriter(path)


_WRITER = textwrap.dedent(
    """
    import sys, time
    from uvta.archive.writer import EpisodeWriter, EpisodeFileConfig
    from uvta.archive.schema import FsrSample
    w = EpisodeWriter(sys.argv[1], EpisodeFileConfig(flush_interval_s=0.2))
    w.add_metadata("uvta.session", {"task": "kill"})
    i = 0
    t0 = time.monotonic()
    while True:
        w.write("/tactile/fsr", FsrSample(seq=i, counts=[i % 4096] * 20), i, i)
        if i % 100 == 0:
            print(i, flush=True)
        i += 1
        time.sleep(0.0005)
    """
)


def test_sigkill_then_repair_recovers_all_but_the_last_flush(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True
    )
    last = 0
    deadline = time.monotonic() + 30
    while last < 1500 and time.monotonic() < deadline:
        last = int(proc.stdout.readline())
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert last >= 1500, "the writer did not get going"
    assert not is_finished(path)
    assert list(find_unfinished(tmp_path)) == [path]

    report = repair_episode(path)
    assert is_finished(path)
    assert (tmp_path / "killed.mcap.unfinished").exists()
    seqs = [r[3].seq for r in read_all(path) if r[0] == "/tactile/fsr"]
    assert seqs == list(range(len(seqs)))  # a prefix, nothing skipped or duplicated
    # flushed every 0.2 s at <= 2 kHz: at most ~0.2 s (+ slack for a loaded machine) is lost
    assert seqs[-1] >= last - 1000, (seqs[-1], last)
    assert report.messages == len(seqs)
    assert list(find_unfinished(tmp_path)) == []


def test_live_file_is_not_taken_for_unfinished(tmp_path: Path) -> None:
    w = EpisodeWriter(tmp_path / "live.mcap", EpisodeFileConfig())
    try:
        assert list(find_unfinished(tmp_path)) == []
    finally:
        w.close()


@pytest.mark.parametrize("fraction", [0.3, 0.5, 0.77, 0.95])
def test_repair_of_a_file_cut_anywhere_keeps_a_gap_free_prefix(tmp_path: Path, fraction) -> None:
    whole = tmp_path / "whole.mcap"
    w = EpisodeWriter(whole, EpisodeFileConfig(flush_interval_s=0.0, chunk_size=4096))
    for i in range(3000):
        w.write("/tactile/fsr", FsrSample(seq=i, counts=[i % 4096] * 20), i, i)
    w.close()
    cut = tmp_path / "cut.mcap"
    data = whole.read_bytes()
    cut.write_bytes(data[: int(len(data) * fraction)])  # torn anywhere, even mid-index
    report = repair_episode(cut)
    seqs = [r[3].seq for r in read_all(cut)]
    assert seqs == list(range(len(seqs)))
    assert report.messages == len(seqs) > 0


def test_the_mcap_floor_in_pyproject_has_the_writer_api_we_call() -> None:
    """The writer flushes chunks through `Writer.flush`, which mcap gained in 1.5.0; an older
    mcap admitted by pyproject would fail on the first episode."""
    import re

    import mcap
    from mcap.writer import Writer
    from packaging.version import Version

    from uvta.tomlsection import tomllib

    deps = tomllib.loads((Path(__file__).resolve().parents[2] / "pyproject.toml").read_text())
    (spec,) = [d for d in deps["project"]["dependencies"] if re.match(r"mcap\s*>=", d)]
    assert Version(spec.split(">=")[1].strip()) >= Version("1.5.0"), spec
    assert callable(getattr(Writer, "flush", None)), mcap.__file__
