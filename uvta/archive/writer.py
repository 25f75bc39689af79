"""One episode, one MCAP file: protobuf channels, bounded chunks, fsync every second, repair.

The writer is single-threaded by design: the recorder's one writer thread owns it. A file
being written is locked (flock) and has no MCAP footer yet; a file with no footer and no lock
is unfinished (its recorder was killed) and `uvta.archive.repair` rebuilds it from the chunks
that reached the disk.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import struct
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)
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
