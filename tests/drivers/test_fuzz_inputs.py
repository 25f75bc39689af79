"""Bad input, fuzzed: the FSR driver on a real pty, the CAN assembly and driver on a python-can
bus, and rig files that are valid TOML with any sections, keys and values.

Whatever arrives, no unexpected exception, no dead driver thread, and every valid frame amid
the garbage still comes out. (The byte-level FSR decoder and arbitrary rig text are fuzzed in
test_fsr.py and test_rig.py.)
"""

from __future__ import annotations

import os
import pty
import re
import threading
import time
import tty

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uvta.capture.rig import RigFileError, parse_rig
from uvta.drivers.base import Sample
from uvta.drivers.exo import ExoConfig, ExoDriver
from uvta.drivers.exo_assembly import Assembler
from uvta.drivers.exo_codec import ExoCalibration, pack_pdo, unpack_pdo
from uvta.drivers.fsr import FsrConfig, FsrDriver
from uvta.drivers.fsr_codec import encode_sample


def wait_for(cond, timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


# -- FSR: arbitrary bytes between valid frames, through a pty into the running driver -------
class PtyBoard:
    """The host end of a real pty with an FsrDriver reading it."""

    def __init__(self) -> None:
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)
        self.seqs: list[int] = []
        self.lock = threading.Lock()
        self.driver = FsrDriver(FsrConfig(port=os.ttyname(self.slave)))
        self.next_seq = 1
        self.t_us = 1_000_000

    def sink(self, s: Sample) -> None:
        with self.lock:
            self.seqs.append(s.seq)

    def frame(self) -> tuple[int, bytes]:
        seq, self.next_seq = self.next_seq, self.next_seq + 1
        self.t_us += 1000
        counts = np.full(20, seq % 4096, np.uint16)
        return seq, encode_sample(seq & 0xFFFF, self.t_us, counts)


@pytest.fixture(scope="module")
def board():
    b = PtyBoard()
    b.driver.start(b.sink)
    try:
        yield b
    finally:
        b.driver.stop()
        os.close(b.master)
        os.close(b.slave)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.binary(max_size=300), st.integers(0, 3)), min_size=1, max_size=8))
def test_fsr_driver_delivers_every_frame_amid_garbage_and_survives(board: PtyBoard, parts) -> None:
    wire, sent = b"", []
    for junk, n in parts:
        wire += junk  # no delimiter of its own: the frame after it ends the packet
        for _ in range(n):
            seq, data = board.frame()
            sent.append(seq)
            wire += data
    os.write(board.master, wire)
    if sent:
        assert wait_for(lambda: set(sent) <= set(board.seqs), 5.0), (sent, board.seqs[-10:])
    else:
        time.sleep(0.02)
    assert board.driver._loops.alive
    assert board.driver.health().state == "running"


# -- CAN: assembling periods amid junk PDOs ---------------------------------------------------
junk_pdo = st.tuples(
    st.integers(1, 6),
    st.one_of(
        st.binary(min_size=1, max_size=1).map(lambda b: bytes([b[0] % 2 * 241]) + bytes(7)),
        st.tuples(st.integers(241, 255), st.binary(min_size=7, max_size=7)).map(
            lambda t: bytes([t[0]]) + t[1]
        ),
    ),
)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.lists(st.integers(0, 16383), min_size=22, max_size=22), min_size=1, max_size=6),
    st.lists(junk_pdo, max_size=30),
    st.lists(st.integers(1, 6), max_size=6),
    st.randoms(use_true_random=False),
)
def test_every_complete_period_amid_junk_and_repeats_is_delivered_once(
    periods, junk, repeat, rnd
) -> None:
    asm = Assembler("exo", (1, 2, 3, 4, 5, 6), ExoCalibration(), 500.0, 0.05, own_sync=True)
    out: list[Sample] = []
    t = 1_000_000_000
    for seq, counts in enumerate(periods):
        asm.on_sync(seq, t)
        frames = [
            (n, pack_pdo(seq % 240 + 1, counts[4 * (n - 1) : min(4 * n, 22)])) for n in range(1, 7)
        ]
        frames += [(n, frames[n - 1][1]) for n in repeat]  # the same PDO again
        frames += junk
        rnd.shuffle(frames)
        for node, data in frames:
            t += 10_000
            out += asm.on_pdo(node, data, t)
        asm.expire(t, idle=False)
    assert [s.seq for s in out] == list(range(len(periods)))
    for s, counts in zip(out, periods, strict=True):
        np.testing.assert_array_equal(s.payload.counts, counts)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=12))
def test_unpack_pdo_takes_8_bytes_and_refuses_the_rest_with_value_error(data: bytes) -> None:
    if len(data) == 8:
        counter, counts = unpack_pdo(data)
        assert counter == data[0] and all(0 <= c < 16384 for c in counts)
    else:
        with pytest.raises(ValueError):
            unpack_pdo(data)


can_frame = st.builds(
    lambda aid, data, err, remote: can.Message(
        arbitration_id=aid,
        data=b"" if remote else data,
        is_error_frame=err,
        is_remote_frame=remote and not err,
        is_extended_id=False,
        dlc=len(data),
    ),
    st.integers(0, 0x7FF),
    st.binary(max_size=8),
    st.booleans(),
    st.booleans(),
)


@pytest.fixture(scope="module")
def exo_bus():
    channel = f"fuzz-{os.getpid()}"
    driver = ExoDriver(ExoConfig(interface="virtual", channel=channel, heartbeat_timeout_s=None))
    driver.start(lambda s: None)
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        yield driver, bus
    finally:
        bus.shutdown()
        driver.stop()


@settings(max_examples=30, deadline=None)
@given(st.lists(can_frame, max_size=40))
def test_exo_driver_threads_survive_any_frames_on_the_bus(exo_bus, frames) -> None:
    driver, bus = exo_bus
    for f in frames:
        bus.send(f)
    time.sleep(0.02)
    assert driver._loops.alive
    assert driver.health().state in ("running", "degraded")


# -- rig files: valid TOML, any content -------------------------------------------------------
KNOWN = {
    "fsr": ["port", "rate_hz", "baudrate", "latency_us"],
    "exo": ["interface", "channel", "bitrate", "rate_hz", "send_sync", "calibration"],
    "camera": ["source", "width", "height", "fps", "exposure"],
    "trackers": ["backend", "reference_serial", "wrist_serial", "replay_file"],
}
name = st.from_regex(r"[a-z][a-z_]{0,8}", fullmatch=True)
value = st.one_of(
    st.integers(-(2**40), 2**40).map(str),
    st.floats(allow_nan=False, allow_infinity=False).map(repr),
    st.booleans().map(lambda b: str(b).lower()),
    st.text(
        st.characters(min_codepoint=32, max_codepoint=126, exclude_characters='"\\'), max_size=12
    ).map(lambda s: f'"{s}"'),
    st.lists(st.integers(0, 9), max_size=3).map(str),
)
section = st.one_of(st.sampled_from(sorted(KNOWN)), name)


@st.composite
def rig_text(draw) -> str:
    lines = []
    for sec in draw(st.lists(section, max_size=4, unique=True)):
        lines.append(f"[{sec}]")
        keys = st.one_of(st.sampled_from(KNOWN.get(sec, ["port"])), name)
        for key in draw(st.lists(keys, max_size=5, unique=True)):
            lines.append(f"{key} = {draw(value)}")
    return "\n".join(lines) + "\n"


@settings(max_examples=400, deadline=None)
@given(rig_text())
def test_any_toml_rig_is_a_rig_or_one_line_naming_its_line_and_key(text: str) -> None:
    try:
        rig = parse_rig(text, "rig.toml")
    except RigFileError as e:
        msg = str(e)
        assert "\n" not in msg and msg.startswith("rig.toml:")
        m = re.match(r"rig\.toml:(\d+): ", msg)
        assert m, msg  # the line it is on
        line = text.splitlines()[int(m.group(1)) - 1]
        key = re.search(r"unknown key '(\w+)'|\] (\w+) (?:=|must)", msg)
        if key:  # the line named holds the key named
            assert line.startswith((key.group(1) or key.group(2)) + " ="), (msg, line)
        return
    for sec in ("fsr", "exo", "camera", "trackers"):
        assert (getattr(rig, sec) is not None) == (f"[{sec}]" in text.splitlines())
