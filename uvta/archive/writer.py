"""One episode, one MCAP file: protobuf channels, bounded chunks, fsync every second, repair.

The writer is single-threaded by design: the recorder's one writer thread owns it. A file
being written is locked (flock) and has no MCAP footer yet; a file with no footer and no lock
is unfinished (its recorder was killed) and `repair_episode` rebuilds it from the chunks that
reached the disk.
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import mmap
import os
import struct
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.data_stream import RecordBuilder
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from uvta.archive.schema import file_descriptor_set

MAGIC = b"\x89MCAP0\r\n"
LIBRARY = "uvta-capture"


class EpisodeWriteError(OSError):
    """Writing the episode file failed (disk full, device gone): what was flushed is kept."""


class _FdStream:
    """The MCAP writer's output: unbuffered writes to the file descriptor.

    Nothing is held in a Python buffer, so after a failed write the file holds exactly what
    reached the kernel and `salvage` can cut it back to a record boundary.
    """

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.pos = 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self.fd, view)
            self.pos += n
            view = view[n:]
        return len(data)

    def tell(self) -> int:
        return self.pos

    def flush(self) -> None:
        pass


@dataclass(frozen=True)
class EpisodeFileConfig:
    """How the file is written."""

    flush_interval_s: float = 1.0  # close the chunk and fsync at least this often
    chunk_size: int = 4 * 1024 * 1024  # bound on one chunk's uncompressed bytes
    compression: str = "zstd"  # "zstd", "lz4" or "none"


class EpisodeWriter:
    """Writes protobuf messages to one MCAP file, durable to the last second."""

    def __init__(self, path: Path, config: EpisodeFileConfig | None = None) -> None:
        self.path = Path(path)
        self.config = config or EpisodeFileConfig()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # never overwrite an episode; unbuffered (see _FdStream)
        self._file = open(self.path, "x+b", buffering=0)  # noqa: SIM115
        fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        self._stream = _FdStream(self._file.fileno())
        compression = {
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE,
        }[self.config.compression]
        self._mcap = Writer(
            self._stream,  # type: ignore[arg-type]
            chunk_size=self.config.chunk_size,
            compression=compression,
        )
        self._mcap.start(profile="", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._last_log_time = 0
        self._last_flush = time.monotonic()
        self.messages = 0
        self.closed = False
        # Offsets up to which the file is complete records on disk (after each fsync), newest
        # last; `on_durable(offset)` is told of each new one.
        self.durable: list[int] = []
        self.on_durable: Callable[[int], None] | None = None
        self._registered: list[Schema | Channel] = []
        self._sync()  # header on disk before the first sample

    def channel(
        self, topic: str, message_class: Any, metadata: dict[str, str] | None = None
    ) -> int:
        """Register `topic` carrying `message_class` (once); returns its channel id."""
        if topic in self._channels:
            return self._channels[topic]
        name = message_class.DESCRIPTOR.full_name
        if name not in self._schemas:
            data = file_descriptor_set(message_class)
            sid = self._mcap.register_schema(name=name, encoding=SchemaEncoding.Protobuf, data=data)
            self._schemas[name] = sid
            self._registered.append(Schema(sid, data, SchemaEncoding.Protobuf, name))
        cid = self._mcap.register_channel(
            topic=topic,
            message_encoding=MessageEncoding.Protobuf,
            schema_id=self._schemas[name],
            metadata=metadata or {},
        )
        self._registered.append(
            Channel(cid, topic, MessageEncoding.Protobuf, dict(metadata or {}), self._schemas[name])
        )
        self._channels[topic] = cid
        return cid

    def write(self, topic: str, message: Any, log_time_ns: int, publish_time_ns: int) -> None:
        """Append one message; `log_time_ns` is clamped so that it never decreases."""
        cid = self._channels.get(topic)
        if cid is None:
            cid = self.channel(topic, type(message))
        log_time_ns = max(int(log_time_ns), self._last_log_time)
        self._last_log_time = log_time_ns
        try:
            self._mcap.add_message(
                channel_id=cid,
                log_time=log_time_ns,
                publish_time=int(publish_time_ns),
                data=message.SerializeToString(),
                sequence=self.messages & 0xFFFFFFFF,
            )
        except OSError as e:
            raise EpisodeWriteError(e.errno, f"writing {self.path}: {e.strerror}") from e
        self.messages += 1
        self.maybe_flush()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record (string map), written through at once."""
        self._mcap.add_metadata(name, {k: str(v) for k, v in data.items()})
        self._sync()

    def add_attachment(self, name: str, data: bytes, media_type: str, log_time_ns: int) -> None:
        """A file stored inside the episode (the hand model, the rig file)."""
        self._mcap.add_attachment(
            create_time=log_time_ns,
            log_time=log_time_ns,
            name=name,
            data=data,
            media_type=media_type,
        )
        self._sync()

    def maybe_flush(self) -> None:
        """Close the open chunk and fsync when the flush interval has passed."""
        if time.monotonic() - self._last_flush >= self.config.flush_interval_s:
            self._sync()

    def _sync(self) -> None:
        try:
            self._mcap.flush()
            os.fsync(self._file.fileno())
        except OSError as e:
            raise EpisodeWriteError(e.errno, f"writing {self.path}: {e.strerror}") from e
        self._last_flush = time.monotonic()
        offset = self._stream.tell()
        if not self.durable or self.durable[-1] != offset:
            self.durable = [*self.durable[-7:], offset]
            if self.on_durable is not None:
                self.on_durable(offset)

    def salvage(self, metadata_at: Callable[[int], dict[str, dict[str, str]]]) -> int:
        """Finish the file in place after a write error (disk full): a valid episode of what
        reached the disk.

        The file is cut back to its newest durable offset, and the metadata records
        `metadata_at(offset)` gives, an index and a footer are appended. If even that does not
        fit, it falls back to older durable offsets (dropping a second each time). Returns the
        offset the data ends at; raises EpisodeWriteError if nothing fits.
        """
        self.closed = True
        fd, last_error = self._file.fileno(), None
        try:
            for offset in reversed(self.durable):
                try:
                    os.ftruncate(fd, offset)
                    _finish_in_place(fd, offset, self._registered, metadata_at(offset))
                    os.fsync(fd)
                    return offset
                except OSError as e:
                    last_error = e
            err = last_error or OSError(0, "nothing durable")
            raise EpisodeWriteError(err.errno, f"finishing {self.path}: {err.strerror}")
        finally:
            with contextlib.suppress(OSError):
                self._file.close()

    def close(self) -> None:
        """Write the summary and index, fsync and release the file; safe twice.

        On failure the file stays open for `salvage`."""
        if self.closed:
            return
        try:
            self._mcap.finish()
            os.fsync(self._file.fileno())
        except OSError as e:
            raise EpisodeWriteError(e.errno, f"finishing {self.path}: {e.strerror}") from e
        self.closed = True
        self._file.close()

    def abandon(self) -> None:
        """Release the file without a summary (after a write error): repair finishes it."""
        if not self.closed:
            self.closed = True
            with contextlib.suppress(OSError):
                self._file.close()


def _finish_in_place(
    fd: int,
    end: int,
    registered: list[Schema | Channel],
    metadata: dict[str, dict[str, str]],
) -> None:
    """Append metadata records, a summary section (schemas, channels, statistics and the
    indexes of the records in the file's first `end` bytes) and the footer at `end`."""
    chunks, metas, attachments = [], [], []
    counts: dict[int, int] = {}
    times: list[int] = []
    pos = len(MAGIC)
    while pos + 9 <= end:
        op, length = struct.unpack("<BQ", os.pread(fd, 9, pos))
        nxt = pos + 9 + length
        if nxt > end:
            break
        if op == Opcode.CHUNK:
            t0, t1, usize = struct.unpack("<QQQ", os.pread(fd, 24, pos + 9))
            (clen,) = struct.unpack("<I", os.pread(fd, 4, pos + 9 + 28))
            compression = os.pread(fd, clen, pos + 9 + 32).decode()
            (csize,) = struct.unpack("<Q", os.pread(fd, 8, pos + 9 + 32 + clen))
            chunks.append(ChunkIndex(0, pos, compression, csize, t1, 0, {}, t0, usize))
            chunks[-1].chunk_length = 9 + length
            times += [t0, t1]
        elif op == Opcode.MESSAGE_INDEX and chunks:
            channel, nbytes = struct.unpack("<HI", os.pread(fd, 6, pos + 9))
            chunks[-1].message_index_offsets[channel] = pos
            chunks[-1].message_index_length = nxt - (min(chunks[-1].message_index_offsets.values()))
            counts[channel] = counts.get(channel, 0) + nbytes // 16
        elif op == Opcode.METADATA:
            (n,) = struct.unpack("<I", os.pread(fd, 4, pos + 9))
            metas.append(MetadataIndex(pos, 9 + length, os.pread(fd, n, pos + 13).decode()))
        elif op == Opcode.ATTACHMENT:
            log_t, create_t, n = struct.unpack("<QQI", os.pread(fd, 20, pos + 9))
            name = os.pread(fd, n, pos + 29).decode()
            (m,) = struct.unpack("<I", os.pread(fd, 4, pos + 29 + n))
            media = os.pread(fd, m, pos + 33 + n).decode()
            (size,) = struct.unpack("<Q", os.pread(fd, 8, pos + 33 + n + m))
            attachments.append(AttachmentIndex(pos, 9 + length, log_t, create_t, size, name, media))
        pos = nxt
    b = RecordBuilder()
    for name, data in metadata.items():
        offset = pos + b.count
        Metadata(name=name, metadata=data).write(b)
        metas.append(MetadataIndex(offset, pos + b.count - offset, name))
    DataEnd(0).write(b)
    summary_start = pos + b.count
    data = b.end()
    schemas = [r for r in registered if isinstance(r, Schema)]
    channels = [r for r in registered if isinstance(r, Channel)]
    stats = Statistics(
        attachment_count=len(attachments),
        channel_count=len(channels),
        channel_message_counts=counts,
        chunk_count=len(chunks),
        message_count=sum(counts.values()),
        message_end_time=max(times, default=0),
        message_start_time=min(times, default=0),
        metadata_count=len(metas),
        schema_count=len(schemas),
    )
    for record in [*schemas, *channels, stats, *metas, *attachments, *chunks]:
        record.write(b)
    summary = b.end()
    crc = zlib.crc32(summary)
    crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, 0), crc)
    Footer(summary_start=summary_start, summary_offset_start=0, summary_crc=crc).write(b)
    tail = data + summary + b.end() + MAGIC
    view = memoryview(tail)
    while view:
        n = os.pwrite(fd, view, end + len(tail) - len(view))
        view = view[n:]


def is_finished(path: Path) -> bool:
    """Whether the file ends with the MCAP footer magic (was closed by its writer)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() < 2 * len(MAGIC):
                return False
            f.seek(-len(MAGIC), os.SEEK_END)
            return f.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


def is_being_written(path: Path) -> bool:
    """Whether another live recorder holds the file's lock."""
    try:
        with open(path, "rb") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)
            return False
    except BlockingIOError:
        return True
    except OSError:
        return False


class RepairError(ValueError):
    """A file repair must not touch (not an MCAP file); one line, nothing was written."""


@dataclass(frozen=True)
class RepairReport:
    """What `repair_episode` recovered."""

    path: Path
    messages: int
    channels: int
    metadata: int
    attachments: int
    lost_tail_bytes: int  # bytes after the last complete record (the unflushed tail)
    damaged_chunks: int = 0  # records that failed their CRC or did not parse, skipped
    damaged_bytes: int = 0


_OPCODES = {int(o) for o in Opcode}
_COMPRESSIONS = (b"", b"zstd", b"lz4")


@dataclass
class _Scan:
    """What a pass over a file's records found besides the records themselves."""

    damaged_chunks: int = 0
    damaged_bytes: int = 0
    good_end: int = len(MAGIC)  # offset just past the last record that parsed


def _parse(record: memoryview) -> list[Any] | None:
    """The records in one top-level record (a chunk's content, CRC-checked); None if damaged."""
    out: list[Any] = []
    stream = io.BytesIO(record)
    try:
        for r in StreamReader(stream, skip_magic=True, validate_crcs=True).records:
            out.append(r)
    except EndOfFile:
        pass
    except Exception:  # damaged bytes fail anywhere: framing, decompressor, CRC, protobuf
        return None
    return out if stream.tell() == len(record) else None


def _chunk_at(mm: mmap.mmap, pos: int) -> int | None:
    """The end of an intact chunk record starting at `pos`, else None."""
    if pos + 9 + 32 > len(mm) or mm[pos] != Opcode.CHUNK:
        return None
    (length,) = struct.unpack_from("<Q", mm, pos + 1)
    (clen,) = struct.unpack_from("<I", mm, pos + 9 + 28)
    end = pos + 9 + length
    if end > len(mm) or clen > 8 or bytes(mm[pos + 41 : pos + 41 + clen]) not in _COMPRESSIONS:
        return None
    return end if _parse(memoryview(mm)[pos:end]) is not None else None


def _resync(mm: mmap.mmap, pos: int) -> int | None:
    """The start of the next intact chunk after damage at `pos`."""
    while (pos := mm.find(bytes([Opcode.CHUNK]), pos)) != -1:
        if _chunk_at(mm, pos) is not None:
            return pos
        pos += 1
    return None


def _salvage(mm: mmap.mmap, scan: _Scan) -> Iterator[Any]:
    """Every record of the data section that parses, in file order; a damaged record (or
    damaged framing) is skipped up to the next intact chunk and counted in `scan`."""
    pos, end = len(MAGIC), len(mm)
    view = memoryview(mm)
    while pos + 9 <= end:
        op, length = struct.unpack_from("<BQ", mm, pos)
        nxt = pos + 9 + length
        if op in (Opcode.DATA_END, Opcode.FOOTER):
            return
        records = _parse(view[pos:nxt]) if op in _OPCODES and nxt <= end else None
        if records is None:
            again = _resync(mm, pos + 1)
            if again is None:  # nothing intact follows: the torn tail
                return
            scan.damaged_chunks += 1
            scan.damaged_bytes += again - pos
            pos = again
            continue
        yield from records
        pos = scan.good_end = nxt


def find_damage(path: Path) -> _Scan:
    """Damaged records in a file's data section (every chunk read and CRC-checked)."""
    scan = _Scan()
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
        for _ in _salvage(mm, scan):
            pass
    return scan


def _check_magic(path: Path) -> None:
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC:
        what = "an empty file" if not head else "not an MCAP file (no MCAP magic bytes)"
        raise RepairError(f"{path}: {what}; nothing written, the file is left as it is")


def _known_channels(mm: mmap.mmap) -> tuple[dict[int, Schema], dict[int, Channel]]:
    """Schemas and channels of a finished file's summary section (they also name channels
    whose records were in a damaged chunk); empty for an unfinished file."""
    footer = len(mm) - len(MAGIC) - 29  # opcode, length, 2 x u64, u32 crc
    if footer <= len(MAGIC) or mm[footer] != Opcode.FOOTER or not _ends_with_magic(mm):
        return {}, {}
    (start,) = struct.unpack_from("<Q", mm, footer + 9)
    records = _parse(memoryview(mm)[start:footer]) if len(MAGIC) < start < footer else None
    schemas = {r.id: r for r in records or [] if isinstance(r, Schema)}
    channels = {r.id: r for r in records or [] if isinstance(r, Channel)}
    return schemas, channels


def _ends_with_magic(mm: mmap.mmap) -> bool:
    """Whether a mapped file ends with the MCAP footer magic."""
    return len(mm) >= 2 * len(MAGIC) and mm[-len(MAGIC) :] == MAGIC


def repair_episode(path: Path, backup: bool = True) -> RepairReport:
    """Rebuild an episode's summary and index from its intact records.

    Used on a file whose recorder was killed (no summary: the torn tail is dropped) and on
    a file with a damaged chunk (every intact chunk around it is kept). The repaired file
    replaces the original atomically; with `backup` the original is kept beside it as
    `<name>.unfinished`. A file that is not MCAP raises RepairError and nothing is written;
    a failed write (disk full) leaves the original as it was and no temporary file.
    """
    path = Path(path)
    _check_magic(path)
    tmp = path.with_name(path.name + ".repairing")
    try:
        report = _repair_into(path, tmp)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    if backup:
        os.replace(path, path.with_name(path.name + ".unfinished"))
    os.replace(tmp, path)
    return report


def _repair_into(path: Path, tmp: Path) -> RepairReport:
    size = path.stat().st_size
    counts = {"messages": 0, "channels": 0, "metadata": 0, "attachments": 0}
    scan = _Scan()
    with (
        open(path, "rb") as src,
        mmap.mmap(src.fileno(), 0, access=mmap.ACCESS_READ) as mm,
        open(tmp, "wb") as dst,
    ):
        out = Writer(dst, compression=CompressionType.ZSTD)
        out.start(profile="", library=LIBRARY + " (repaired)")
        known_schemas, known_channels = _known_channels(mm)
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        pending: dict[int, Channel] = {}

        def schema(sid: int) -> int:
            if sid not in schema_ids and sid in known_schemas:
                s = known_schemas[sid]
                schema_ids[sid] = out.register_schema(s.name, s.encoding, s.data)
            return schema_ids.get(sid, 0)

        def channel(ch: Channel) -> int:
            cid = out.register_channel(
                ch.topic, ch.message_encoding, schema(ch.schema_id), dict(ch.metadata)
            )
            counts["channels"] += 1
            return cid

        for record in _salvage(mm, scan):
            if isinstance(record, Schema):
                if record.id not in schema_ids:
                    schema_ids[record.id] = out.register_schema(
                        record.name, record.encoding, record.data
                    )
            elif isinstance(record, Channel):
                if record.id not in channel_ids:
                    pending[record.id] = record
            elif isinstance(record, Message):
                cid = record.channel_id
                if cid not in channel_ids:
                    ch = pending.pop(cid, None) or known_channels.get(cid)
                    if ch is None:  # its channel record was lost with a damaged chunk
                        continue
                    channel_ids[cid] = channel(ch)
                out.add_message(
                    channel_ids[cid],
                    record.log_time,
                    record.data,
                    record.publish_time,
                    record.sequence,
                )
                counts["messages"] += 1
            elif isinstance(record, Metadata):
                out.add_metadata(record.name, dict(record.metadata))
                counts["metadata"] += 1
            elif isinstance(record, Attachment):
                out.add_attachment(
                    record.create_time,
                    record.log_time,
                    record.name,
                    record.media_type,
                    record.data,
                )
                counts["attachments"] += 1
        for ch in pending.values():  # channels that never got a message still belong to it
            channel(ch)
        out.add_metadata(
            "uvta.repair",
            {
                "repaired_at_ns": str(time.time_ns()),
                "original_bytes": str(size),
                "damaged_chunks": str(scan.damaged_chunks),
                "damaged_bytes": str(scan.damaged_bytes),
            },
        )
        out.finish()
        dst.flush()
        os.fsync(dst.fileno())
    finished = is_finished(path)
    return RepairReport(
        path=path,
        lost_tail_bytes=0 if finished else max(0, size - scan.good_end),
        damaged_chunks=scan.damaged_chunks,
        damaged_bytes=scan.damaged_bytes,
        **counts,
    )
