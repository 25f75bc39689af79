"""The wire protocols against the literal bytes of docs/protocols.md.

Every hex string here is typed from the document, whose examples were worked out by hand
and with a bitwise CRC, never with the codec under test. Each is decoded (fields must
match the document) and encoded (bytes must match the document), and the deviations the
document promises are driven through the real FSR driver on a pty.
"""

from __future__ import annotations

import math
import os
import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from uvta.drivers.exo_assembly import Assembler
from uvta.drivers.exo_codec import (
    ExoCalibration,
    decode_heartbeat,
    heartbeat_message,
    next_sync_counter,
    pack_pdo,
    pdo_message,
    sync_message,
    unpack_pdo,
)
from uvta.drivers.fsr import FsrConfig, FsrDriver
from uvta.drivers.fsr_codec import (
    OP_PING,
    OP_SET_RATE,
    OP_START,
    OP_STOP,
    Command,
    FrameError,
    Reply,
    SampleFrame,
    crc16,
    decode_frame,
    encode_command,
    encode_reply,
    encode_sample,
)


def hexbytes(text: str) -> bytes:
    return bytes.fromhex(" ".join(text.split()))


# --- FSR board (docs/protocols.md, "FSR board") ---------------------------------------------

COUNTS = [0, 1, 2, 3, 255, 256, 4095, 2048, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100, 110, 120]
S1 = hexbytes("""
    08 01 01 FF FF 40 42 0F 01 01 02 01 02 02 02 03 02 FF 01 04 01 FF 0F 03
    08 0A 02 14 02 1E 02 28 02 32 02 3C 02 46 02 50 02 5A 02 64 02 6E 02 78
    03 8F B7 00""")  # fmt: skip
S2 = hexbytes("""
    03 01 01 01 04 28 46 0F 01 01 02 01 02 02 02 03 02 FF 01 04 01 FF 0F 03
    08 0A 02 14 02 1E 02 28 02 32 02 3C 02 46 02 50 02 5A 02 64 02 6E 02 78
    03 83 9F 00""")  # fmt: skip
S1_BODY = hexbytes("""
    01 01 FF FF 40 42 0F 00 00 00 01 00 02 00 03 00 FF 00 00 01 FF 0F 00 08
    0A 00 14 00 1E 00 28 00 32 00 3C 00 46 00 50 00 5A 00 64 00 6E 00 78 00""")  # fmt: skip
S3 = hexbytes("""
    08 01 01 FF FF 40 42 0F 01 01 02 01 02 02 02 03 02 FF 01 04 01 FF 0F 03
    08 0A 02 14 02 1E 02 28 02 32 02 3C 02 46 02 50 02 5A 02 64 02 6E 02 78
    03 8F B6 00""")  # fmt: skip
C1 = hexbytes("04 01 04 01 02 01 01 01 01 03 0C EE 00")
C2 = hexbytes("04 01 04 02 04 03 E8 03 01 03 74 2A 00")
C3 = hexbytes("04 01 04 03 02 02 01 01 01 03 3D 60 00")
C4 = hexbytes("04 01 04 04 02 04 01 01 01 03 FC B4 00")
R1 = hexbytes("04 01 03 02 01 03 E1 4E 00")
R2 = hexbytes("04 01 03 02 04 01 C0 5E 00")
R3 = hexbytes("04 01 03 05 04 02 33 EB 00")
D1 = hexbytes("04 01 01 07" + " 01" * 42 + " 03 C0 B3 00")  # 19 counts
D2 = hexbytes("04 01 09 07" + " 01" * 44 + " 03 C4 9D 00")  # type 9
D3 = hexbytes("04 01 02 10 02 64" + " 01" * 42 + " 03 4A 1A 00")  # status frame


def test_doc_examples_are_as_long_as_the_document_says() -> None:
    assert [len(f) for f in (S1, S2, S3)] == [52, 52, 52]
    assert [len(f) for f in (C1, C2, C3, C4)] == [13] * 4
    assert [len(f) for f in (R1, R2, R3)] == [9] * 3
    assert (len(D1), len(D2), len(D3)) == (50, 52, 52)
    for f in (S1, S2, S3, C1, C2, C3, C4, R1, R2, R3, D1, D2, D3):
        assert f.index(0) == len(f) - 1  # COBS: the delimiter is the only zero


def test_the_document_shows_these_bytes() -> None:
    """The constants here are the document's: a changed example must change both."""
    doc = (Path(__file__).resolve().parents[2] / "docs" / "protocols.md").read_text()
    tokens = " " + " ".join(re.findall(r"(?<![0-9A-Za-z])[0-9A-F]{2}(?![0-9A-Za-z])", doc)) + " "
    frames = (S1, S2, S3, S1_BODY, C1, C2, C3, C4, R1, R2, R3, D1, D2, D3)
    for data in [*frames, *(d for _, d in (X1, X2, X3, X4, X5, X6))]:
        assert f" {data.hex(' ').upper()} " in tokens


def test_crc_check_value_and_the_documented_crcs() -> None:
    assert crc16(b"123456789") == 0x29B1
    assert crc16(S1_BODY) == 0xB78F
    assert crc16(hexbytes("01 03 02 00 00")) == 0x4EE1


def test_sample_with_zeros_decodes_and_encodes_to_the_document() -> None:
    f = decode_frame(S1[:-1])
    assert isinstance(f, SampleFrame) and not f.status
    assert (f.seq, f.t_dev_us) == (65535, 1_000_000)
    assert f.counts.tolist() == COUNTS
    assert encode_sample(65535, 1_000_000, np.array(COUNTS)) == S1
    g = decode_frame(S2[:-1])
    assert (g.seq, g.t_dev_us, g.counts.tolist()) == (0, 1_001_000, COUNTS)
    assert encode_sample(65536, 1_001_000, np.array(COUNTS)) == S2  # seq wraps to its width


def test_bad_crc_is_a_crc_error() -> None:
    with pytest.raises(FrameError) as e:
        decode_frame(S3[:-1])
    assert e.value.crc


def test_commands_and_replies_decode_and_encode_to_the_document() -> None:
    table = [
        (C1, Command(1, OP_START, 0)),
        (C2, Command(2, OP_SET_RATE, 1000)),
        (C3, Command(3, OP_STOP, 0)),
        (C4, Command(4, OP_PING, 0)),
    ]
    for wire, cmd in table:
        assert decode_frame(wire[:-1]) == cmd
        assert encode_command(*cmd) == wire
    for wire, reply in ((R1, Reply(2, 0)), (R2, Reply(2, 1)), (R3, Reply(5, 2))):
        assert decode_frame(wire[:-1]) == reply
        assert encode_reply(*reply) == wire


def test_wrong_length_and_unknown_type_are_malformed_not_crc_errors() -> None:
    for wire in (D1, D2):
        with pytest.raises(FrameError) as e:
            decode_frame(wire[:-1])
        assert not e.value.crc
    st = decode_frame(D3[:-1])
    assert isinstance(st, SampleFrame) and st.status and (st.seq, st.t_dev_us) == (16, 100)


# A frame encoder written from the document alone (bitwise CRC, COBS by its definition), so
# that the driver can be fed many frames without using the codec under test to make them.
def _ref_crc(data: bytes) -> int:
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


def _ref_cobs(data: bytes) -> bytes:
    return b"".join(bytes((len(block) + 1,)) + block for block in data.split(b"\x00"))


def _ref_sample(seq: int, t_us: int, counts: list[int]) -> bytes:
    body = bytes((1, 1)) + (seq & 0xFFFF).to_bytes(2, "little") + t_us.to_bytes(4, "little")
    body += b"".join(c.to_bytes(2, "little") for c in counts)
    return _ref_cobs(body + _ref_crc(body).to_bytes(2, "little")) + b"\x00"


def test_reference_encoder_agrees_with_the_document() -> None:
    assert _ref_sample(65535, 1_000_000, COUNTS) == S1
    assert _ref_sample(0, 1_001_000, COUNTS) == S2


class _Board:
    """A pty whose master end plays the board: the driver opens the slave as its port."""

    def __init__(self) -> None:
        self.master, slave = os.openpty()
        self.port = os.ttyname(slave)
        self._slave = slave  # held open so the pty survives the driver's reopen

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self.master, view[:4096])
            view = view[n:]

    def read_available(self, timeout_s: float = 1.0) -> bytes:
        import select

        out = b""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if select.select([self.master], [], [], 0.05)[0]:
                out += os.read(self.master, 4096)
            elif out:
                break
        return out

    def close(self) -> None:
        os.close(self.master)
        os.close(self._slave)


@pytest.fixture
def board():
    b = _Board()
    samples: list = []
    drv = FsrDriver(FsrConfig(port=b.port, rate_hz=1000))
    drv.start(samples.append)
    yield b, drv, samples
    drv.stop()
    b.close()


def _wait(cond, timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < end:
        time.sleep(0.01)


def test_driver_sends_start_then_set_rate_and_never_waits(board) -> None:
    b, drv, samples = board
    assert b.read_available() == C1 + C2  # sent at open, without any reply from the board
    b.write(S1 + S2)  # still no reply: the samples flow anyway
    _wait(lambda: len(samples) == 2)
    assert [s.seq for s in samples] == [65535, 65536]  # the wrap is not a gap
    assert [s.device_time_ns for s in samples] == [1_000_000_000, 1_001_000_000]
    assert drv.health().dropped == 0


def test_driver_counts_each_deviation_as_documented(board) -> None:
    b, drv, samples = board
    b.write(S1 + S3 + D1 + D2 + D3 + R1 + S2)
    _wait(lambda: len(samples) == 2)
    time.sleep(0.05)
    h = drv.health()
    assert [s.seq for s in samples] == [65535, 65536]
    assert h.crc_errors == 1
    assert h.extra["malformed"] == 2  # wrong length, unknown type
    assert h.extra["other_frames"] == 1  # the status frame
    assert h.extra["replies"] == 1


def test_driver_takes_a_board_faster_than_its_set_rate(board) -> None:
    b, drv, samples = board
    n = 4000  # 4 s of samples at the set 1 kHz, written in a few ms
    wire = b"".join(_ref_sample(k, 5_000 + 1000 * k, COUNTS) for k in range(n))
    t0 = time.monotonic()
    b.write(wire)
    _wait(lambda: len(samples) == n, timeout_s=10.0)
    assert time.monotonic() - t0 < 3.5  # faster than 1 kHz: nothing throttles
    assert [s.seq for s in samples] == list(range(n))
    assert samples[-1].device_time_ns == (5_000 + 1000 * (n - 1)) * 1000
    assert drv.health().dropped == 0 and drv.health().crc_errors == 0


# --- Exoskeleton (docs/protocols.md, "Exoskeleton") ----------------------------------------

X1 = (0x080, hexbytes("F0"))
X2 = (0x080, hexbytes("01"))
X3 = (0x181, hexbytes("05 00 C0 FF 4F 23 05 00"))
X4 = (0x182, hexbytes("F0 00 20 00 08 00 02 80"))
X5 = (0x186, hexbytes("F0 BC 0A C0 0F 00 00 00"))
X6 = (0x186, hexbytes("01 BD 4A C0 0F 00 00 00"))


def test_sync_counter_wraps_240_to_1() -> None:
    for (cob, data), counter in ((X1, 240), (X2, 1)):
        m = sync_message(counter)
        assert (m.arbitration_id, bytes(m.data)) == (cob, data)
    assert next_sync_counter(240) == 1


def test_tpdo_packing_matches_the_document() -> None:
    cases = [
        (X3, 1, 5, [0x0000, 0x3FFF, 0x1234, 0x0001]),
        (X4, 2, 240, [0x2000] * 4),
        (X5, 6, 240, [0x0ABC, 0x3F00]),
        (X6, 6, 1, [0x0ABD, 0x3F01]),
    ]
    for (cob, data), node, counter, counts in cases:
        assert unpack_pdo(data) == (counter, tuple(counts + [0] * (4 - len(counts))))
        assert pack_pdo(counter, counts) == data
        m = pdo_message(node, counter, counts)
        assert (m.arbitration_id, bytes(m.data)) == (cob, data)


def test_heartbeats_match_the_document() -> None:
    for node, state, cob, data in ((1, 0x05, 0x701, "05"), (6, 0x7F, 0x706, "7F")):
        m = heartbeat_message(node, state)
        assert (m.arbitration_id, bytes(m.data)) == (cob, hexbytes(data))
    assert decode_heartbeat(hexbytes("85")) == 0x05  # toggle bit ignored


def test_node6_two_joints_across_the_counter_wrap() -> None:
    """The real assembler joins literal TPDOs into samples on both sides of 240 -> 1."""
    asm = Assembler("exo", (1, 2, 3, 4, 5, 6), ExoCalibration(), 500.0, 0.05, own_sync=True)
    other = hexbytes("00 00 20 00 08 00 02 80")[1:]  # nodes 1-5 as in X4: all 0x2000
    out = []
    for seq, node6 in ((239, X5[1]), (240, X6[1])):
        asm.on_sync(seq, 1_000_000 * seq)
        counter = node6[0]
        for node in (1, 2, 3, 4, 5):
            out += asm.on_pdo(node, bytes((counter,)) + other, 1_000_000 * seq + node)
        out += asm.on_pdo(6, node6, 1_000_000 * seq + 6)
    assert [s.seq for s in out] == [239, 240]
    assert [s.payload.sync_counter for s in out] == [240, 1]
    first, second = (s.payload for s in out)
    assert first.counts[20:].tolist() == [0x0ABC, 0x3F00]
    assert second.counts[20:].tolist() == [0x0ABD, 0x3F01]
    assert first.angles[20:] == pytest.approx([1.05384, -0.09817], abs=1e-5)
    assert first.counts[:20].tolist() == [0x2000] * 20
    assert first.angles[0] == pytest.approx(math.pi)  # half a turn wraps to +pi
    assert asm.dropped == 0


def test_tpdos_with_a_bad_counter_are_dropped() -> None:
    asm = Assembler("exo", (6,), ExoCalibration(), 500.0, 0.05, own_sync=True)
    asm.on_sync(0, 0)
    assert asm.on_pdo(6, hexbytes("00 BC 0A C0 0F 00 00 00"), 1) == []  # counter 0
    assert asm.on_pdo(6, hexbytes("F1 BC 0A C0 0F 00 00 00"), 2) == []  # counter 241
    assert asm.stats["bad_counters"] == 2
    ok = asm.on_pdo(6, hexbytes("01 BC 0A C0 0F 00 00 00"), 3)
    assert [s.seq for s in ok] == [0]


def test_exo_driver_on_a_bus_of_literal_nodes() -> None:
    """The real driver on a virtual bus whose nodes answer with the document's bytes, one of
    them deviating: a 7-byte TPDO, a doubled answer, and a node left pre-operational."""
    import can

    from uvta.drivers.exo import ExoConfig, ExoDriver

    channel = f"uvta-golden-{os.getpid()}"
    bus = can.Bus(interface="virtual", channel=channel)
    seen: list[int] = []
    stop = threading.Event()

    def nodes() -> None:
        while not stop.is_set():
            m = bus.recv(0.05)
            if m is None or m.arbitration_id != 0x080:
                continue
            c = m.data[0]
            seen.append(c)
            if c == 1:  # the driver is listening now: heartbeats, node 3 pre-operational
                for node, state in ((1, "05"), (2, "05"), (3, "7F"), (4, "05"), (5, "05")):
                    bus.send(can.Message(arbitration_id=0x700 + node, data=hexbytes(state)))
                bus.send(can.Message(arbitration_id=0x706, data=hexbytes("85")))  # toggle bit
            for node in (1, 2, 3, 4, 5):
                bus.send(can.Message(arbitration_id=0x180 + node, data=bytes((c,)) + X4[1][1:]))
            bus.send(can.Message(arbitration_id=0x186, data=bytes((c,)) + X5[1][1:]))
            if c == 3:
                bus.send(can.Message(arbitration_id=0x182, data=bytes((c,)) + X4[1][1:7]))
                bus.send(can.Message(arbitration_id=0x181, data=bytes((c,)) + X4[1][1:]))

    got: list = []
    drv = ExoDriver(ExoConfig(interface="virtual", channel=channel, rate_hz=100.0))
    worker = threading.Thread(target=nodes, daemon=True)
    worker.start()
    drv.start(got.append)
    try:
        _wait(lambda: len(got) >= 20)
        h = drv.health()
    finally:
        drv.stop()
        stop.set()
        worker.join(2.0)
        bus.shutdown()
    assert seen[:5] == [1, 2, 3, 4, 5]  # the SYNC counter starts at 1
    assert [s.payload.sync_counter for s in got[:5]] == [1, 2, 3, 4, 5]
    assert all(s.payload.counts[20:].tolist() == [0x0ABC, 0x3F00] for s in got)
    assert all(s.payload.counts[:20].tolist() == [0x2000] * 20 for s in got)
    assert h.extra["bad_pdos"] == 1 and h.extra["duplicate_pdos"] == 1
    assert "node 3 (index_DIP..middle_PIP) reports NMT state pre-operational" in h.message
    assert [s.seq for s in got] == list(range(len(got)))  # the deviations cost no sample
