"""uvta.archive.reader reads real episode files and names what is wrong with bad ones."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from uvta.archive.layout import find_episodes
from uvta.archive.reader import ArchiveError, open_episode
from uvta.archive.schema import CompressedImage, FsrSample
from uvta.archive.topics import CAMERA_IMAGE, EXO, FSR, TF
from uvta.archive.writer import EpisodeFileConfig, EpisodeWriter
from uvta.capture.messages import MessageBuilder
from uvta.drivers.base import CameraFrame, ExoReading, FsrReading, Sample, TrackerPose
from uvta.sim.scene import WRIST_T_CAMERA, WRIST_T_TRACKER, Scene, matrix_pose

T0 = 1_800_000_000_000_000_000
SESSION = {"task": "pour", "episode_id": "e1", "start_time": "2027-01-15T08:00:00.000+00:00"}
_JPEG = cv2.imencode(".jpg", np.zeros((24, 32, 3), np.uint8))[1].tobytes()


def _samples(seconds: float) -> list[Sample]:
    """100 Hz FSR, exo and trackers and a 10 fps camera from the scripted scene."""
    scene = Scene()
    out = []
    for k in range(int(seconds * 100)):
        t, ns = k / 100, T0 + k * 10_000_000
        out.append(Sample("fsr", k, ns, ns, FsrReading(scene.fsr_counts(t))))
        q = scene.joints(t)
        out.append(Sample("exo", k, ns, ns, ExoReading(q, np.zeros(22, np.uint16), k % 256)))
        for role in ("reference", "wrist"):
            p, quat = matrix_pose(scene.tracker_pose(role, t))
            out.append(Sample(f"tracker/{role}", k, ns, ns, TrackerPose(role, role, p, quat)))
        if k % 10 == 0:
            out.append(Sample("camera/wrist", k // 10, ns, ns, CameraFrame(_JPEG, 32, 24)))
    return out


def write_episode(path: Path, seconds: float = 1.0, compression: str = "zstd") -> list:
    """An episode as the recorder writes it; returns the (topic, log, publish, msg) written."""
    builder = MessageBuilder(WRIST_T_TRACKER, WRIST_T_CAMERA)
    w = EpisodeWriter(path, EpisodeFileConfig(compression=compression, chunk_size=64 * 1024))
    w.add_metadata("uvta.session", SESSION)
    w.add_metadata("uvta.calibration", {"status": "uncalibrated"})
    w.add_attachment("rig.toml", b"[fsr]\nport = 'x'\n", "application/toml", T0)
    written = []
    for s in _samples(seconds):
        capture = s.device_time_ns - 2_000_000  # capture precedes arrival
        for out in builder.build(s, capture):
            w.write(out.topic, out.message, s.host_arrival_ns, capture)
            written.append((out.topic, s.host_arrival_ns, capture, out.message))
    w.add_metadata("uvta.summary", {"duration_s": f"{seconds:.3f}", "degraded": "false"})
    w.close()
    return written


def test_episode_gives_metadata_topics_messages_and_attachments(tmp_path: Path) -> None:
    path = tmp_path / "e1.mcap"
    written = write_episode(path)
    ep = open_episode(path)
    assert ep.session == SESSION
    assert ep.calibration == {"status": "uncalibrated"}
    assert ep.summary["duration_s"] == "1.000"
    topics = ep.topics()
    assert topics[FSR].count == 100 and topics[FSR].schema == "uvta.FsrSample"
    assert topics[EXO].count == 100 and topics[EXO].schema == "uvta.ExoSample"
    assert topics[CAMERA_IMAGE].count == 10
    assert topics[CAMERA_IMAGE].schema == "foxglove.CompressedImage"
    assert topics[TF].count == 100 and topics[TF].schema == "foxglove.FrameTransforms"
    assert topics["/tracker/wrist/pose"].schema == "foxglove.PoseInFrame"
    assert ep.message_count == len(written)
    assert ep.time_range() == (written[0][1], written[-1][1])

    got = list(ep.messages())
    assert [m.log_time_ns for m in got] == sorted(m.log_time_ns for m in got)
    assert sorted((m.topic, m.log_time_ns, m.publish_time_ns) for m in got) == sorted(
        (t, lt, pt) for t, lt, pt, _ in written
    )
    fsr = [m for m in got if m.topic == FSR]
    scene = Scene()
    for k, m in enumerate(fsr):  # decoded values are what went in
        assert list(m.message.counts) == scene.fsr_counts(k / 100).tolist()
        assert m.message.seq == k
    raw = {(m.topic, m.log_time_ns): m.message for m in ep.messages(topics=[FSR], decode=False)}
    want = {(t, lt): msg.SerializeToString() for t, lt, _, msg in written if t == FSR}
    assert raw == want
    (att,) = ep.attachments()
    assert (att.name, att.media_type, att.data) == (
        "rig.toml",
        "application/toml",
        b"[fsr]\nport = 'x'\n",
    )


def test_truncated_episode_says_run_uvta_repair(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    write_episode(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ArchiveError) as e:
        open_episode(path)
    msg = str(e.value)
    assert str(path) in msg and "unfinished" in msg and "uvta-repair" in msg
    assert "\n" not in msg


def test_bit_flip_in_a_chunk_fails_its_crc(tmp_path: Path) -> None:
    path = tmp_path / "flip.mcap"
    write_episode(path, compression="none")
    ep = open_episode(path)
    chunk = ep._summary.chunk_indexes[1]
    data = bytearray(path.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length - 20] ^= 0x10
    path.write_bytes(bytes(data))
    ep = open_episode(path)  # the summary is intact; the damage shows when reading
    with pytest.raises(ArchiveError, match="CRC mismatch") as e:
        list(ep.messages())
    assert str(path) in str(e.value) and "damaged" in str(e.value)


def test_bit_flip_in_a_compressed_chunk_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "flipz.mcap"
    write_episode(path)
    chunk = open_episode(path)._summary.chunk_indexes[0]
    data = bytearray(path.read_bytes())
    data[chunk.chunk_start_offset + chunk.chunk_length // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ArchiveError, match="damaged"):
        list(open_episode(path).messages())


def test_wrong_schema_on_a_known_topic(tmp_path: Path) -> None:
    path = tmp_path / "wrong.mcap"
    w = EpisodeWriter(path)
    w.add_metadata("uvta.session", SESSION)
    w.channel(FSR, CompressedImage)
    w.write(FSR, CompressedImage(format="jpeg"), T0, T0)
    w.close()
    with pytest.raises(
        ArchiveError, match=r"carries foxglove\.CompressedImage, expected uvta\.FsrSample"
    ):
        open_episode(path)


def test_not_an_episode(tmp_path: Path) -> None:
    text = tmp_path / "notes.mcap"
    text.write_text("hello, not an MCAP file\n" * 10)
    with pytest.raises(ArchiveError, match="not an MCAP file"):
        open_episode(text)
    bare = tmp_path / "bare.mcap"
    w = EpisodeWriter(bare)
    w.write(FSR, FsrSample(seq=1), T0, T0)
    w.close()
    with pytest.raises(ArchiveError, match=r"not a UVTA episode \(no uvta.session"):
        open_episode(bare)
    with pytest.raises(ArchiveError, match="no such episode file"):
        open_episode(tmp_path / "missing.mcap")


def test_episode_being_recorded_is_not_opened(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    w = EpisodeWriter(path)
    w.add_metadata("uvta.session", SESSION)
    try:
        with pytest.raises(ArchiveError, match="being recorded right now"):
            open_episode(path)
    finally:
        w.close()
    assert open_episode(path).session == SESSION


def test_find_episodes_skips_unfinished_and_discarded(tmp_path: Path) -> None:
    a = tmp_path / "pour" / "20270115" / "a.mcap"
    write_episode(a, seconds=0.1)
    (tmp_path / "pour" / "20270115" / "b.mcap.unfinished").write_bytes(b"x")
    shutil.copy(a, a.with_name("c.mcap.discarded"))
    d = tmp_path / "wipe" / "20270116" / "d.mcap"
    d.parent.mkdir(parents=True)
    shutil.copy(a, d)
    assert find_episodes(tmp_path) == [a, d]
    assert find_episodes(a) == [a]


@pytest.mark.parametrize("chunk_kib, reorder", [(4096, "swap pairs"), (2, "reversed")])
def test_messages_come_in_the_mcap_librarys_log_time_order(
    tmp_path: Path, chunk_kib: int, reorder: str
) -> None:
    """A file written out of log-time order (by the mcap library's writer: ours never does)
    reads back as the mcap library's own log-time merge orders it, within one chunk (read
    chunk by chunk) and across overlapping chunks (merged)."""
    from mcap.reader import make_reader
    from mcap_protobuf.writer import Writer

    from uvta.archive import reader

    builder = MessageBuilder(WRIST_T_TRACKER, WRIST_T_CAMERA)
    rows = [
        (o, s.host_arrival_ns) for s in _samples(0.5) for o in builder.build(s, s.host_arrival_ns)
    ]
    if reorder == "swap pairs":  # each pair later-first; equal times stay in writing order
        rows = [r for k in range(0, len(rows) - 1, 2) for r in (rows[k + 1], rows[k])]
    else:
        rows = rows[::-1]
    path = tmp_path / "ep.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_kib * 1024)
        w.add_metadata("uvta.session", SESSION)
        for out, t in rows:
            w.write_message(out.topic, out.message, t, t - 1000)
        w.finish()
    ep = open_episode(path)
    assert reader._chunks_in_time_order(ep._summary) == (reorder == "swap pairs")
    with open(path, "rb") as f:
        want = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()]
    assert [(t, lt) for t, lt, _ in want] != [(o.topic, t) for o, t in rows]  # reordered
    got = [(m.topic, m.log_time_ns, m.message.SerializeToString()) for m in ep.messages()]
    assert got == want and len(got) == len(rows)
    raw = [(m.topic, m.log_time_ns, m.message) for m in ep.messages(decode=False)]
    assert raw == want
    fsr = [m.log_time_ns for m in ep.messages([FSR])]
    assert fsr == [t for topic, t, _ in want if topic == FSR]
