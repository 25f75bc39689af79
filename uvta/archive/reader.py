"""Reading episode archives: the one module that opens the MCAP files `uvta-capture` writes.

Review, training and calibration read episodes only through `open_episode`. A file that is
unfinished (its recorder was killed), damaged (a chunk fails its CRC or does not decode) or
not an episode at all raises `ArchiveError`, one line that names the file and says what to do.
Messages decode from the protobuf schemas stored in the file itself.
"""

from __future__ import annotations

import itertools
import re
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

from google.protobuf.message import DecodeError
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap.well_known import MessageEncoding
from mcap_protobuf.decoder import DecoderFactory

from uvta.archive.topics import (
    CAMERA_IMAGE,
    DIAGNOSTICS,
    EXO,
    FSR,
    ROBOT_EE_COMMAND,
    ROBOT_EE_POSE,
    ROBOT_HAND_COMMAND,
    ROBOT_HAND_STATE,
    TF,
)
from uvta.archive.writer import MAGIC, is_being_written, is_finished

try:  # the mcap reader decompresses zstd chunks with it; a damaged chunk raises its error
    from zstandard import ZstdError
except ImportError:  # pragma: no cover - mcap depends on zstandard
    ZstdError = McapError  # type: ignore[assignment,misc]

#: Schema each known topic must carry; other topics may carry any protobuf message.
EXPECTED_SCHEMAS: dict[str, str] = {
    CAMERA_IMAGE: "foxglove.CompressedImage",
    FSR: "uvta.FsrSample",
    EXO: "uvta.ExoSample",
    TF: "foxglove.FrameTransforms",
    DIAGNOSTICS: "uvta.Diagnostics",
    ROBOT_EE_POSE: "foxglove.PoseInFrame",
    ROBOT_EE_COMMAND: "foxglove.PoseInFrame",
    ROBOT_HAND_STATE: "uvta.SharpaJoints",
    ROBOT_HAND_COMMAND: "uvta.SharpaJoints",
}
_PATTERN_SCHEMAS = (
    (re.compile(r"/camera/[^/]+/image"), "foxglove.CompressedImage"),  # every named camera
    (re.compile(r"/tracker/[^/]+/pose"), "foxglove.PoseInFrame"),
    (re.compile(r"/tracker/[^/]+/raw"), "uvta.TrackerSample"),
    (re.compile(r"/robot/tactile/[^/]+/deformation"), "foxglove.RawImage"),
)
SESSION, CALIBRATION, SUMMARY = "uvta.session", "uvta.calibration", "uvta.summary"
#: A simulated episode's scene (where the cup and bowl stood, the fill); real ones have none.
SCENE = "uvta.scene"
# What a damaged file makes the mcap reader, the decompressor or protobuf raise (TypeError:
# a damaged schema record that protobuf cannot build into its descriptor pool).
_DAMAGE = (McapError, DecodeError, ZstdError, ValueError, KeyError, TypeError, struct.error,
           EOFError)  # fmt: skip


class ArchiveError(Exception):
    """An episode file that cannot be read: one line naming the file and what to do."""


class TopicInfo(NamedTuple):
    """One topic of an episode."""

    count: int  # messages
    schema: str  # protobuf message name, e.g. uvta.FsrSample
    channel_metadata: dict[str, str]


class ArchiveMessage(NamedTuple):
    """One message: log time = host arrival, publish time = estimated capture time (epoch ns)."""

    topic: str
    log_time_ns: int
    publish_time_ns: int
    message: Any  # the decoded protobuf message (or the raw bytes with decode=False)


@dataclass(frozen=True)
class Attachment:
    """A file stored inside the episode (the rig file, a hand model)."""

    name: str
    media_type: str
    data: bytes
    log_time_ns: int


def expected_schema(topic: str) -> str | None:
    """The schema name an episode must use on `topic`, or None for a free topic."""
    if topic in EXPECTED_SCHEMAS:
        return EXPECTED_SCHEMAS[topic]
    for pattern, name in _PATTERN_SCHEMAS:
        if pattern.fullmatch(topic):
            return name
    return None


class Episode:
    """An opened, checked episode file; messages are read from disk on demand."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._check_finished()
        try:
            with open(self.path, "rb") as f:
                reader = SeekingReader(f, validate_crcs=True)
                summary = reader.get_summary()
                if summary is None:
                    raise self._error("has no summary section; run uvta-repair on it")
                self.metadata: dict[str, dict[str, str]] = {
                    m.name: dict(m.metadata) for m in reader.iter_metadata()
                }
        except ArchiveError:
            raise
        except OSError as e:
            raise self._error(f"cannot be read ({e.strerror})") from None
        except _DAMAGE as e:
            raise self._error(f"is damaged ({_why(e)}); it cannot be read as an episode") from None
        self._summary = summary
        self._check_episode()

    # -- what is in it ------------------------------------------------------------------------
    @property
    def session(self) -> dict[str, str]:
        """The `uvta.session` record: task, episode id, operator, start time, calibration id."""
        return self.metadata.get(SESSION, {})

    @property
    def calibration(self) -> dict[str, str]:
        """The `uvta.calibration` record (status, calibration id, the JSON document)."""
        return self.metadata.get(CALIBRATION, {})

    @property
    def summary(self) -> dict[str, str]:
        """The `uvta.summary` record written when the episode closed (empty after a repair)."""
        return self.metadata.get(SUMMARY, {})

    def topics(self) -> dict[str, TopicInfo]:
        """Topic -> message count, schema name and channel metadata, sorted by topic."""
        stats = self._summary.statistics
        counts = stats.channel_message_counts if stats else {}
        out: dict[str, TopicInfo] = {}
        for cid, ch in sorted(self._summary.channels.items(), key=lambda kv: kv[1].topic):
            schema = self._summary.schemas.get(ch.schema_id)
            prev = out.get(ch.topic)
            n = counts.get(cid, 0) + (prev.count if prev else 0)
            out[ch.topic] = TopicInfo(n, schema.name if schema else "", dict(ch.metadata))
        return out

    def time_range(self) -> tuple[int, int]:
        """(first, last) message log time, epoch ns; (0, 0) for an episode with no messages."""
        stats = self._summary.statistics
        if stats is None or stats.message_count == 0:
            return (0, 0)
        return (stats.message_start_time, stats.message_end_time)

    @property
    def message_count(self) -> int:
        """All messages in the file."""
        stats = self._summary.statistics
        return stats.message_count if stats else 0

    # -- reading ------------------------------------------------------------------------------
    def messages(
        self, topics: Iterable[str] | None = None, decode: bool = True
    ) -> Iterator[ArchiveMessage]:
        """Messages in log-time order, decoded (or raw bytes); a damaged chunk raises."""
        wanted = None if topics is None else list(topics)
        try:
            with open(self.path, "rb") as f:
                if _chunks_in_time_order(self._summary):
                    yield from self._chunk_by_chunk(f, wanted, decode)
                    return
                factories = [DecoderFactory()] if decode else []
                reader = SeekingReader(f, validate_crcs=True, decoder_factories=factories)
                if decode:
                    for _schema, ch, msg, obj in reader.iter_decoded_messages(wanted):
                        yield ArchiveMessage(ch.topic, msg.log_time, msg.publish_time, obj)
                else:
                    for _schema, ch, msg in reader.iter_messages(wanted):
                        yield ArchiveMessage(ch.topic, msg.log_time, msg.publish_time, msg.data)
        except OSError as e:
            raise self._error(f"cannot be read ({e.strerror})") from None
        except _DAMAGE as e:
            raise self._error(
                f"is damaged ({_why(e)}); messages before the damage were read, "
                "the rest of this chunk is lost"
            ) from None

    def _chunk_by_chunk(
        self, f: Any, topics: list[str] | None, decode: bool
    ) -> Iterator[ArchiveMessage]:
        """The messages of chunks that do not overlap in time, one chunk at a time, each
        chunk's sorted by log time: the order of the mcap reader's log-time merge (ties in
        file order) without its per-message heap, a third of the time of a full read."""
        summary = self._summary
        ids = (
            None
            if topics is None
            else {c for c, ch in summary.channels.items() if ch.topic in topics}
        )
        decoders: dict[int, Any] = {}
        factory = DecoderFactory()
        for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            offsets = index.message_index_offsets
            if ids is not None and offsets and not ids.intersection(offsets):
                continue  # the chunk holds none of the wanted topics
            f.seek(index.chunk_start_offset + 1 + 8)  # past the record's opcode and length
            records = breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True)
            found = [r for r in records if isinstance(r, Message)]
            found.sort(key=lambda r: r.log_time)  # stable: ties stay in file order
            for r in found:
                if ids is not None and r.channel_id not in ids:
                    continue
                ch = summary.channels[r.channel_id]
                if not decode:
                    yield ArchiveMessage(ch.topic, r.log_time, r.publish_time, r.data)
                    continue
                decoder = decoders.get(r.channel_id)
                if decoder is None:
                    schema = summary.schemas.get(ch.schema_id)
                    decoder = decoders[r.channel_id] = factory.decoder_for(
                        ch.message_encoding, schema
                    )
                yield ArchiveMessage(ch.topic, r.log_time, r.publish_time, decoder(r.data))

    def attachments(self) -> list[Attachment]:
        """Every attachment stored in the episode."""
        try:
            with open(self.path, "rb") as f:
                reader = SeekingReader(f, validate_crcs=True)
                return [
                    Attachment(a.name, a.media_type, bytes(a.data), a.log_time)
                    for a in reader.iter_attachments()
                ]
        except OSError as e:
            raise self._error(f"cannot be read ({e.strerror})") from None
        except _DAMAGE as e:
            raise self._error(f"is damaged ({_why(e)})") from None

    # -- checks -------------------------------------------------------------------------------
    def _error(self, what: str) -> ArchiveError:
        return ArchiveError(f"{self.path}: {what}")

    def _check_finished(self) -> None:
        if not self.path.is_file():
            raise self._error("no such episode file")
        try:
            with open(self.path, "rb") as f:
                head = f.read(len(MAGIC))
        except OSError as e:
            raise self._error(f"cannot be read ({e.strerror})") from None
        if head != MAGIC:
            raise self._error("not an MCAP file (wrong magic bytes); expected a .mcap episode")
        if is_finished(self.path):
            return
        if is_being_written(self.path):
            raise self._error("is being recorded right now; open it when the episode has ended")
        raise self._error(
            "is unfinished (its recorder stopped before closing it); "
            f"run `uvta-repair {self.path}` to recover it"
        )

    def _check_episode(self) -> None:
        if SESSION not in self.metadata:
            raise self._error(
                "not a UVTA episode (no uvta.session metadata); record episodes with uvta-capture"
            )
        for ch in self._summary.channels.values():
            if ch.message_encoding != MessageEncoding.Protobuf:
                raise self._error(
                    f"topic {ch.topic} is {ch.message_encoding!r}-encoded; episodes are protobuf"
                )
            want = expected_schema(ch.topic)
            schema = self._summary.schemas.get(ch.schema_id)
            got = schema.name if schema else "no schema"
            if want is not None and got != want:
                raise self._error(
                    f"topic {ch.topic} carries {got}, expected {want}; "
                    "not an episode of this format"
                )


def _why(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    detail = text[0] if text else ""
    name = type(e).__name__
    if "crc" in detail.lower() or "CRC" in name:
        return f"CRC mismatch: {detail}"
    return f"{name}: {detail}" if detail else name


def _chunks_in_time_order(summary: Any) -> bool:
    """Whether each chunk's messages all come at or after the previous chunk's, in file order
    (what the recorder writes): then reading chunk by chunk gives log-time order."""
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    pairs = itertools.pairwise(chunks)
    return bool(chunks) and all(b.message_start_time >= a.message_end_time for a, b in pairs)


def read_summary(stream: Any) -> Any:
    """The summary section of an MCAP stream (CRC-checked), or None when it has none or it
    cannot be read (an unfinished or damaged file)."""
    try:
        return SeekingReader(stream, validate_crcs=True).get_summary()
    except _DAMAGE:
        return None


def open_episode(path: Path | str) -> Episode:
    """Open and check one episode file; raises ArchiveError with a one-line reason."""
    return Episode(Path(path))


__all__ = [
    "ArchiveError",
    "ArchiveMessage",
    "Attachment",
    "Episode",
    "TopicInfo",
    "expected_schema",
    "open_episode",
]
