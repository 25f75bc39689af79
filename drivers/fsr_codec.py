"""The FSR board's wire format: frame codec and the resynchronising stream decoder.

Little-endian frames ending in a CRC-16/CCITT-FALSE over the bytes before it, COBS-encoded
and terminated by 0x00 (docs/protocols.md, "FSR board").
"""

from __future__ import annotations

import binascii
import struct
from typing import NamedTuple

import numpy as np
from cobs import cobs

VERSION = 1
TYPE_SAMPLE, TYPE_STATUS, TYPE_REPLY, TYPE_COMMAND = 1, 2, 3, 4
OP_START, OP_STOP, OP_SET_RATE, OP_PING = 1, 2, 3, 4
N_TAXELS = 20
ADC_MAX = 4095  # the board's 12-bit ADC full scale

_HEAD = struct.Struct("<BBHI")  # version, type, seq, t_dev_us; 20 counts follow
_COMMAND = struct.Struct("<BBHBI")
_REPLY = struct.Struct("<BBHB")
_U16 = np.dtype("<u2")
_LENGTH = {TYPE_SAMPLE: 50, TYPE_STATUS: 50, TYPE_COMMAND: 11, TYPE_REPLY: 7}  # with CRC
# COBS adds exactly one byte to a packet under 254 bytes: encoded sizes without the 0x00.
_ENCODED_SIZES = (51, 12, 8)
_MALFORMED, _CRC_BAD = 0, 1


class SampleFrame(NamedTuple):
    """A type-1 sample (or, with `status`, a type-2 status frame of the same layout)."""

    seq: int
    t_dev_us: int
    counts: np.ndarray  # (20,) uint16, read-only view of the frame
    status: bool = False


class Command(NamedTuple):
    """A host-to-board command (type 4)."""

    seq: int
    op: int
    arg: int = 0


class Reply(NamedTuple):
    """The board's answer to a command (type 3); status 0 is ok."""

    seq: int
    status: int = 0


Frame = SampleFrame | Command | Reply


class FrameError(ValueError):
    """A packet that is not a valid frame; `crc` tells a checksum failure from the rest."""

    def __init__(self, message: str, crc: bool = False) -> None:
        super().__init__(message)
        self.crc = crc


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor)."""
    return binascii.crc_hqx(data, 0xFFFF)


def _frame(body: bytes) -> bytes:
    return cobs.encode(body + crc16(body).to_bytes(2, "little")) + b"\x00"


def encode_sample(seq: int, t_dev_us: int, counts: np.ndarray, status: bool = False) -> bytes:
    """Wire bytes (COBS, 0x00-terminated) of a sample frame; counters wrap to their width."""
    c = np.asarray(counts)
    if c.shape != (N_TAXELS,):
        raise ValueError(f"counts must have shape (20,), got {c.shape}")
    kind = TYPE_STATUS if status else TYPE_SAMPLE
    head = _HEAD.pack(VERSION, kind, seq & 0xFFFF, t_dev_us & 0xFFFFFFFF)
    return _frame(head + c.astype(_U16).tobytes())


def encode_command(seq: int, op: int, arg: int = 0) -> bytes:
    """Wire bytes of a host-to-board command."""
    return _frame(_COMMAND.pack(VERSION, TYPE_COMMAND, seq & 0xFFFF, op, arg & 0xFFFFFFFF))


def encode_reply(seq: int, status: int = 0) -> bytes:
    """Wire bytes of the board's reply to command `seq`."""
    return _frame(_REPLY.pack(VERSION, TYPE_REPLY, seq & 0xFFFF, status))


def _try_decode(packet: bytes) -> Frame | int:
    """The frame in one COBS packet (no 0x00), or _MALFORMED / _CRC_BAD; never raises."""
    try:
        raw = cobs.decode(packet)
    except cobs.DecodeError:
        return _MALFORMED
    n = len(raw)
    if n not in (50, 11, 7):
        return _MALFORMED
    kind = raw[1]
    if raw[0] != VERSION or _LENGTH.get(kind) != n:  # not frame-shaped: noise, not a CRC error
        return _MALFORMED
    if binascii.crc_hqx(raw[:-2], 0xFFFF) != raw[-2] | raw[-1] << 8:
        return _CRC_BAD
    if kind <= TYPE_STATUS:
        _, _, seq, t_us = _HEAD.unpack_from(raw)
        counts = np.frombuffer(raw, _U16, N_TAXELS, 8)
        return SampleFrame(seq, t_us, counts, kind == TYPE_STATUS)
    if kind == TYPE_COMMAND:
        _, _, seq, op, arg = _COMMAND.unpack_from(raw)
        return Command(seq, op, arg)
    return Reply(raw[2] | raw[3] << 8, raw[4])


def decode_frame(packet: bytes) -> Frame:
    """Decode one packet (the bytes between two 0x00 delimiters); raises FrameError."""
    out = _try_decode(bytes(packet))
    if out == _CRC_BAD:
        raise FrameError("CRC mismatch", crc=True)
    if isinstance(out, int):
        raise FrameError("not a valid COBS frame of a known type and length")
    return out


class FrameDecoder:
    """Incremental decoder: feed any byte chunks, get the valid frames back; never raises.

    Every non-empty packet ends as exactly one of: a frame, a CRC error, an oversize packet
    or a malformed one. A packet that is longer than a frame but ends in a valid frame (line
    noise or a half frame before it) still yields that frame. `garbage_bytes` counts every
    non-delimiter byte that is not part of a decoded frame.
    """

    def __init__(self, max_packet: int = 256) -> None:
        self.max_packet = max(max_packet, _ENCODED_SIZES[0])
        self._buf = b""
        self._oversized = False
        self.bytes_fed = 0
        self.frames = 0
        self.crc_errors = 0
        self.malformed = 0
        self.oversize = 0
        self.garbage_bytes = 0

    @property
    def pending(self) -> int:
        """Bytes held waiting for their delimiter."""
        return len(self._buf)

    def feed(self, data: bytes) -> list[Frame]:
        """Decode what `data` completes; keeps the unfinished tail for the next call."""
        self.bytes_fed += len(data)
        out: list[Frame] = []
        if b"\x00" in data:
            parts = (self._buf + data).split(b"\x00")
            self._buf = parts.pop()
            for p in parts:
                if len(p) == 51 and not self._oversized:  # the usual case: one whole sample
                    f = _try_decode(p)
                    if not isinstance(f, int):
                        self.frames += 1
                        out.append(f)
                        continue
                if p:
                    self._packet(p, out)
                self._oversized = False
        else:
            self._buf += data
        if len(self._buf) > self.max_packet:  # no delimiter for too long: keep a frame's worth
            keep = _ENCODED_SIZES[0]
            self.garbage_bytes += len(self._buf) - keep
            self._buf = self._buf[-keep:]
            self._oversized = True
        return out

    def flush(self) -> None:
        """Discard an unfinished packet (e.g. the port went away); its bytes are garbage."""
        self.garbage_bytes += len(self._buf)
        if self._buf:
            if self._oversized:
                self.oversize += 1
            else:
                self.malformed += 1
        self._buf = b""
        self._oversized = False

    def _packet(self, p: bytes, out: list[Frame]) -> None:
        n = len(p)
        result: Frame | int = _MALFORMED
        if n in _ENCODED_SIZES:
            result = _try_decode(p)
        if isinstance(result, int):
            for size in _ENCODED_SIZES:  # a valid frame at the end of a longer packet
                if size < n:
                    tail = _try_decode(p[-size:])
                    if not isinstance(tail, int):
                        self.garbage_bytes += n - size
                        n, result = size, tail
                        break
        if not isinstance(result, int):
            self.frames += 1
            out.append(result)
            return
        self.garbage_bytes += n
        if self._oversized or n > self.max_packet:
            self.oversize += 1
        elif result == _CRC_BAD:
            self.crc_errors += 1
        else:
            self.malformed += 1


def seq_wraps(step: int, dt_us: int, rate_hz: float, bits: int = 16) -> int:
    """Whole counter wraps missed by a seq step of `step` over a device-time gap of `dt_us`.

    Seq alone cannot tell a gap of n from n + 65536 samples; the device clock (u32 us, 71
    minutes) can, given the sample rate.
    """
    if rate_hz <= 0 or dt_us <= 0:
        return 0
    expected = dt_us * 1e-6 * rate_hz
    return max(0, round((expected - step) / (1 << bits)))
