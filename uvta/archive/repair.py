"""Repair: an unfinished or damaged episode rebuilt from the records that reached the disk.

Every chunk is read and CRC-checked on its own; a torn tail is dropped and a damaged chunk is
skipped while the intact ones around it are kept. The summary, if the file has one, is read
through `uvta.archive.reader` (it names channels whose records were in a damaged chunk).
"""

from __future__ import annotations

import contextlib
import io
import mmap
import os
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from uvta.archive.reader import read_summary
from uvta.archive.writer import LIBRARY, MAGIC, is_finished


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
    """Schemas and channels of a finished file's summary (they also name channels whose
    records were in a damaged chunk); empty for an unfinished file."""
    summary = read_summary(io.BytesIO(mm))
    if summary is None:
        return {}, {}
    return dict(summary.schemas), dict(summary.channels)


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
