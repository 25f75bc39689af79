"""One episode, one MCAP file: protobuf channels, bounded chunks, fsync every second, repair.

The writer is single-threaded by design: the recorder's one writer thread owns it. A file
being written is locked (flock) and has no MCAP footer yet; a file with no footer and no lock
is unfinished (its recorder was killed) and `repair_episode` rebuilds it from the chunks that
reached the disk.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

from capture.schema import file_descriptor_set

MAGIC = b"\x89MCAP0\r\n"
LIBRARY = "uvta-capture"


class EpisodeWriteError(OSError):
    """Writing the episode file failed (disk full, device gone): what was flushed is kept."""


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
        self._file = open(self.path, "xb")  # never overwrite an episode  # noqa: SIM115
        fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        compression = {
            "zstd": CompressionType.ZSTD,
            "lz4": CompressionType.LZ4,
            "none": CompressionType.NONE,
        }[self.config.compression]
        self._mcap = Writer(self._file, chunk_size=self.config.chunk_size, compression=compression)
        self._mcap.start(profile="", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._last_log_time = 0
        self._last_flush = time.monotonic()
        self.messages = 0
        self.closed = False
        self._sync()  # header on disk before the first sample

    def channel(
        self, topic: str, message_class: Any, metadata: dict[str, str] | None = None
    ) -> int:
        """Register `topic` carrying `message_class` (once); returns its channel id."""
        if topic in self._channels:
            return self._channels[topic]
        name = message_class.DESCRIPTOR.full_name
        if name not in self._schemas:
            self._schemas[name] = self._mcap.register_schema(
                name=name,
                encoding=SchemaEncoding.Protobuf,
                data=file_descriptor_set(message_class),
            )
        cid = self._mcap.register_channel(
            topic=topic,
            message_encoding=MessageEncoding.Protobuf,
            schema_id=self._schemas[name],
            metadata=metadata or {},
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

    def close(self) -> None:
        """Write the summary and index, fsync and release the file; safe twice."""
        if self.closed:
            return
        self.closed = True
        try:
            self._mcap.finish()
            os.fsync(self._file.fileno())
        except OSError as e:
            raise EpisodeWriteError(e.errno, f"finishing {self.path}: {e.strerror}") from e
        finally:
            self._file.close()

    def abandon(self) -> None:
        """Release the file without a summary (after a write error): repair finishes it."""
        if not self.closed:
            self.closed = True
            with contextlib.suppress(OSError):
                self._file.close()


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


def find_unfinished(root: Path) -> Iterator[Path]:
    """Episode files under `root` whose recorder died before finishing them."""
    for path in sorted(Path(root).rglob("*.mcap")):
        if not is_finished(path) and not is_being_written(path):
            yield path


@dataclass(frozen=True)
class RepairReport:
    """What `repair_episode` recovered."""

    path: Path
    messages: int
    channels: int
    metadata: int
    attachments: int
    lost_tail_bytes: int  # bytes after the last complete record (the unflushed tail)


def repair_episode(path: Path, backup: bool = True) -> RepairReport:
    """Rebuild an unfinished episode's summary and index from its complete records.

    The repaired file replaces the original atomically; with `backup` the original is kept
    beside it as `<name>.unfinished`.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".repairing")
    size = path.stat().st_size
    counts = {"messages": 0, "channels": 0, "metadata": 0, "attachments": 0}
    good_bytes = 0
    with open(path, "rb") as src, open(tmp, "wb") as dst:
        out = Writer(dst, compression=CompressionType.ZSTD)
        out.start(profile="", library=LIBRARY + " (repaired)")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        pending: list[Channel] = []
        reader = StreamReader(src, skip_magic=False)
        try:
            for record in reader.records:
                if isinstance(record, Schema):
                    schema_ids[record.id] = out.register_schema(
                        record.name, record.encoding, record.data
                    )
                elif isinstance(record, Channel):
                    pending.append(record)
                elif isinstance(record, Message):
                    for ch in pending:
                        channel_ids[ch.id] = out.register_channel(
                            ch.topic,
                            ch.message_encoding,
                            schema_ids.get(ch.schema_id, 0),
                            dict(ch.metadata),
                        )
                        counts["channels"] += 1
                    pending.clear()
                    out.add_message(
                        channel_ids[record.channel_id],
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
                good_bytes = src.tell()
        except (McapError, EOFError, ValueError, KeyError, OSError, struct.error):
            pass  # the torn tail: everything before it is already copied
        for ch in pending:  # channels that never got a message still belong to the file
            out.register_channel(
                ch.topic, ch.message_encoding, schema_ids.get(ch.schema_id, 0), dict(ch.metadata)
            )
            counts["channels"] += 1
        out.add_metadata(
            "uvta.repair", {"repaired_at_ns": str(time.time_ns()), "original_bytes": str(size)}
        )
        out.finish()
        dst.flush()
        os.fsync(dst.fileno())
    if backup:
        os.replace(path, path.with_name(path.name + ".unfinished"))
    os.replace(tmp, path)
    return RepairReport(path=path, lost_tail_bytes=max(0, size - good_bytes), **counts)
