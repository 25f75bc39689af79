"""FSR board: the frame codec, the stream decoder, and the driver against the emulated board
over a real pty (the emulator logs every frame it generated and what became of it)."""

from __future__ import annotations

import os
import pty
import time
import tty

import numpy as np
import pytest
from cobs import cobs
from hypothesis import given, settings
from hypothesis import strategies as st

from uvta.drivers.base import DeviceError
from uvta.drivers.fsr import FsrConfig, FsrDriver
from uvta.drivers.fsr_codec import (
    OP_PING,
    OP_SET_RATE,
    OP_START,
    OP_STOP,
    Command,
    FrameDecoder,
    FrameError,
    Reply,
    SampleFrame,
    crc16,
    decode_frame,
    encode_command,
    encode_reply,
    encode_sample,
    seq_wraps,
)
from uvta.sim.fsr_emulator import (
    DELIVERED,
    DROPPED,
    FIFO_FULL,
    UNPLUGGED,
    FsrEmulator,
    FsrEmulatorConfig,
)


def wait_for(cond, timeout_s: float = 15.0) -> bool:
    """Poll `cond` until it holds; generous timeouts keep tests robust on a busy machine."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return bool(cond())


@pytest.fixture
def fsr_rig(tmp_path):
    """Factory: an emulated board plus a started driver on its pty, torn down afterwards."""
    made: list[tuple[FsrEmulator, FsrDriver]] = []

    def make(driver: dict | None = None, **emulator):
        emu = FsrEmulator(FsrEmulatorConfig(**emulator), workdir=tmp_path / f"emu{len(made)}")
        emu.start()
        drv = FsrDriver(FsrConfig(port=emu.port, **(driver or {})))
        got: list = []
        made.append((emu, drv))
        drv.start(got.append)
        return emu, drv, got

    yield make
    for emu, drv in made:
        drv.stop()
        emu.stop()


def log_index(samples, seq_start: int = 0) -> np.ndarray:
    """Index into the emulator log of each received sample (from its unwrapped seq)."""
    seqs = np.array([s.seq for s in samples], dtype=np.int64)
    return (seqs[0] - seq_start) % 65536 + (seqs - seqs[0])


def assert_matches_log(samples, sent, seq_start: int = 0) -> np.ndarray:
    """Every received sample equals what the board sent; returns the log indices."""
    idx = log_index(samples, seq_start)
    rec = sent[idx]
    assert (rec["code"] == DELIVERED).all()
    assert ((np.array([s.seq for s in samples]) & 0xFFFF) == rec["seq"]).all()
    t_us = np.array([s.device_time_ns for s in samples]) // 1000
    assert ((t_us & 0xFFFFFFFF) == rec["t_dev_us"]).all()
    assert all(s.device_time_ns % 1000 == 0 for s in samples)
    counts = np.stack([s.payload.counts for s in samples])
    assert counts.dtype == np.uint16 and counts.shape == (len(samples), 20)
    np.testing.assert_array_equal(counts, rec["counts"])
    return idx


# --- codec ------------------------------------------------------------------------------------


def test_crc_is_ccitt_false():
    assert crc16(b"123456789") == 0x29B1


def test_codec_round_trip_and_framing():
    counts = np.arange(0, 4000, 200, dtype=np.uint16)
    wire = encode_sample(70_000, 2**32 + 5, counts)
    assert len(wire) == 52 and wire[-1] == 0 and 0 not in wire[:-1]
    f = decode_frame(wire[:-1])
    assert isinstance(f, SampleFrame) and not f.status
    assert (f.seq, f.t_dev_us) == (70_000 & 0xFFFF, 5)
    np.testing.assert_array_equal(f.counts, counts)
    assert decode_frame(encode_command(7, OP_SET_RATE, 500)[:-1]) == Command(7, OP_SET_RATE, 500)
    assert decode_frame(encode_reply(7, 0)[:-1]) == Reply(7, 0)
    assert decode_frame(encode_sample(1, 2, counts, status=True)[:-1]).status


def test_decode_frame_tells_crc_from_malformed():
    wire = bytearray(encode_sample(1, 2, np.full(20, 0x0102)))
    wire[20] ^= 0x10  # a data byte (no zeros in this frame): only the CRC can notice
    with pytest.raises(FrameError) as e:
        decode_frame(bytes(wire[:-1]))
    assert e.value.crc
    with pytest.raises(FrameError) as e:
        decode_frame(wire[:30])
    assert not e.value.crc


def _frame_strategy():
    counts = st.lists(st.integers(0, 65535), min_size=20, max_size=20)
    sample = st.builds(
        lambda s, t, c: encode_sample(s, t, np.array(c)),
        st.integers(0, 65535),
        st.integers(0, 2**32 - 1),
        counts,
    )
    command = st.builds(encode_command, st.integers(0, 65535), st.integers(0, 255), st.integers(0))
    reply = st.builds(encode_reply, st.integers(0, 65535), st.integers(0, 255))
    return st.one_of(sample, command, reply)


def _feed_in_chunks(dec: FrameDecoder, data: bytes, cuts: list[int]) -> list:
    out, pos = [], 0
    for c in [*sorted({c % (len(data) + 1) for c in cuts}), len(data)]:
        out += dec.feed(data[pos:c])
        pos = c
    return out


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=3000), st.lists(st.integers(0, 10_000), max_size=20))
def test_decoder_never_raises_and_accounts_every_byte(data, cuts):
    dec = FrameDecoder()
    frames = _feed_in_chunks(dec, data, cuts)
    sizes = {SampleFrame: 51, Command: 12, Reply: 8}
    in_frames = sum(sizes[type(f)] for f in frames)
    assert dec.bytes_fed == len(data)
    assert dec.garbage_bytes + in_frames + data.count(0) + dec.pending == len(data)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.tuples(st.binary(max_size=80), _frame_strategy(), st.booleans()), min_size=1, max_size=12
    ),
    st.lists(st.integers(0, 10_000), max_size=10),
)
def test_decoder_finds_frames_inside_garbage(segments, cuts):
    stream, expected, bad = b"", [], 0
    for junk, wire, corrupt in segments:
        if corrupt:  # a frame with a flipped payload bit, in its own packet: a CRC error
            raw = bytearray(cobs.decode(wire[:-1]))
            raw[len(raw) // 2] ^= 0x01
            stream += b"\x00" + cobs.encode(bytes(raw)) + b"\x00"
            bad += 1
        else:  # line noise before a frame, glued to it unless the noise ends in 0x00
            stream += junk + wire
            expected.append(decode_frame(wire[:-1]))
    dec = FrameDecoder()
    got = _feed_in_chunks(dec, stream, cuts)
    assert _normalise(got) == _normalise(expected)
    assert dec.crc_errors >= bad
    if not any(0 in junk for junk, _, _ in segments):  # no noise packet of its own
        assert dec.crc_errors == bad


def _normalise(frames) -> list:
    return [(type(f), *(x.tolist() if isinstance(x, np.ndarray) else x for x in f)) for f in frames]


def test_decoder_oversize_packet_then_recovers():
    dec = FrameDecoder(max_packet=256)
    wire = encode_sample(3, 4, np.ones(20))
    frames = dec.feed(b"\x07" * 1000 + b"\x00" + wire)
    assert len(frames) == 1 and dec.oversize == 1 and dec.garbage_bytes == 1000
    frames = dec.feed(b"\x05" * 700 + wire)  # noise glued to a frame: the frame survives
    assert len(frames) == 1 and dec.oversize == 1 and dec.garbage_bytes == 1700


def test_seq_wraps_from_device_time():
    assert seq_wraps(50, 50_000, 1000.0) == 0
    assert seq_wraps(50, (65536 + 50) * 1000, 1000.0) == 1
    assert seq_wraps(50, (3 * 65536 + 50) * 1000, 1000.0) == 3


# --- driver against the emulated board --------------------------------------------------------


def test_decoded_samples_equal_what_the_board_sent(fsr_rig):
    emu, drv, got = fsr_rig(skew_ppm=100.0, offset_us=123_456_789, seed=3)
    t0, c0 = time.monotonic(), drv.health().cpu_s
    assert wait_for(lambda: len(got) >= 2000)
    assert drv.health().state == "running"
    drv.stop()
    h = drv.health()
    cpu_share = (h.cpu_s - c0) / (time.monotonic() - t0)
    sent = emu.sent()
    idx = assert_matches_log(got, sent)
    assert (np.diff(idx) == 1).all()
    assert h.state == "stopped" and h.dropped == 0 and h.crc_errors == 0
    assert h.received == len(got) and h.extra["garbage_bytes"] == 0
    assert h.extra["replies"] == 2  # start and set-rate answered
    assert got[0].host_arrival_ns >= sent["true_ns"][idx[0]]
    assert cpu_share < 0.25, f"FSR driver used {cpu_share:.1%} of a core at 1 kHz"
    drv.stop()  # twice is fine
    assert drv.health().received == len(got)


def test_dropped_frames_counted_exactly(fsr_rig):
    emu, drv, got = fsr_rig()
    assert wait_for(lambda: len(got) >= 200)
    emu.drop(37)
    n = len(got)
    assert wait_for(lambda: len(got) >= n + 300)
    drv.stop()
    sent = emu.sent()
    idx = assert_matches_log(got, sent)
    in_range = sent["code"][idx[0] : idx[-1] + 1]
    assert (in_range == DROPPED).sum() == 37
    assert drv.health().dropped == 37 == (idx[-1] - idx[0] + 1) - len(got)


def test_corruption_never_delivers_a_wrong_sample(fsr_rig):
    emu, drv, got = fsr_rig(seed=5)
    assert wait_for(lambda: len(got) >= 100)
    emu.corrupt(0.002)  # ~10% of frames hit
    n = len(got)
    assert wait_for(lambda: len(got) >= n + 1500)
    emu.corrupt(0.0)
    n = len(got)
    assert wait_for(lambda: len(got) >= n + 100)
    drv.stop()
    sent = emu.sent()
    idx = assert_matches_log(got, sent)  # nothing corrupted got through
    codes = sent["code"][idx[0] : idx[-1] + 1]
    # a frame is lost only if it was hit itself: noise glued to the next frame spares it
    assert set(idx.tolist()) == set((np.flatnonzero(codes == DELIVERED) + idx[0]).tolist())
    h = drv.health()
    assert h.dropped == (codes != DELIVERED).sum() > 50
    assert 0 < h.crc_errors <= (codes != DELIVERED).sum()
    assert h.extra["garbage_bytes"] > 0


def test_garbage_and_half_frames_counted_exactly(fsr_rig):
    emu, drv, got = fsr_rig()
    assert wait_for(lambda: len(got) >= 100)
    zeros = emu.garbage(500)["zeros"]
    emu.half_frame()
    n = len(got)
    assert wait_for(lambda: len(got) >= n + 200)
    h = drv.health()
    assert h.extra["garbage_bytes"] == 500 - zeros + 25
    assert h.dropped == 0 and h.crc_errors == 0


def test_half_frame_at_start(fsr_rig):
    _, drv, got = fsr_rig(half_frame_at_start=True)
    assert wait_for(lambda: len(got) >= 100)
    h = drv.health()
    assert h.extra["garbage_bytes"] == 25 and h.extra["malformed"] == 1
    assert h.dropped == 0


def test_unplug_replug_reconnects_and_reports_the_gap(fsr_rig):
    emu, drv, got = fsr_rig()
    assert wait_for(lambda: len(got) >= 200)
    start_ns = emu.unplug(1.2)
    assert wait_for(lambda: drv.health().state == "reconnecting", 5)
    n_before = len(got)
    assert emu.wait_event("replug", 10) is not None
    assert wait_for(lambda: drv.health().reconnects == 1 and len(got) >= n_before + 300)
    drv.stop()
    sent = emu.sent()
    idx = assert_matches_log(got, sent)
    h = drv.health()
    assert h.reconnects == 1 and h.message == ""
    assert 1.1 < h.extra["last_gap_s"] < 5.0
    lost = np.setdiff1d(np.arange(idx[0], idx[-1] + 1), idx)
    unplugged = np.flatnonzero(sent["code"] == UNPLUGGED)
    assert len(unplugged) >= 1000 and np.isin(unplugged, lost).all()
    # the rest were lost with the old pty's buffer or before the reopen
    resumed_ns = got[n_before].host_arrival_ns
    others = np.setdiff1d(lost, unplugged)
    assert (sent["true_ns"][others] > start_ns - 200_000_000).all()
    assert (sent["true_ns"][others] < resumed_ns).all()
    assert h.dropped == len(lost)


def test_full_fifo_drops_whole_frames_until_the_host_reads(tmp_path):
    with FsrEmulator(workdir=tmp_path) as emu:
        assert wait_for(lambda: emu.stats()["fifo_full"] > 0)  # nobody reading yet
        got: list = []
        drv = FsrDriver(FsrConfig(port=emu.port))
        drv.start(got.append)
        try:
            assert wait_for(lambda: len(got) >= 200)
        finally:
            drv.stop()
        sent = emu.sent()
        assert (sent["code"] == FIFO_FULL).sum() == emu.stats()["fifo_full"]
        idx = assert_matches_log(got, sent)
        assert drv.health().dropped == (idx[-1] - idx[0] + 1) - len(got) == 0


def test_counters_wrap(fsr_rig):
    seq_start, offset = 65536 - 300, 2**32 - 250_000
    emu, drv, got = fsr_rig(seq_start=seq_start, offset_us=offset)
    assert wait_for(lambda: len(got) >= 800)
    drv.stop()
    assert_matches_log(got, emu.sent(), seq_start)
    seqs = np.array([s.seq for s in got])
    t_ns = np.array([s.device_time_ns for s in got])
    assert (np.diff(seqs) == 1).all() and seqs[-1] > 65536
    assert (np.diff(t_ns) == 1_000_000).all() and t_ns[-1] > 2**32 * 1000


def test_stop_start_and_ping_commands(fsr_rig):
    emu, drv, got = fsr_rig()
    assert wait_for(lambda: len(got) >= 100)
    assert drv.send(OP_STOP) and drv.send(OP_PING)
    assert wait_for(lambda: not emu.stats()["streaming"])
    time.sleep(0.05)  # let the last bursts in flight arrive
    n = len(got)
    time.sleep(0.2)
    assert len(got) == n  # the board is quiet
    assert drv.send(OP_START)
    assert wait_for(lambda: len(got) >= n + 100)
    drv.stop()
    h = drv.health()
    assert h.dropped == 0 and h.extra["replies"] == 5  # seq does not advance while stopped
    assert_matches_log(got, emu.sent())


def test_set_rate_command_changes_the_board_rate(fsr_rig):
    emu, drv, got = fsr_rig(driver={"rate_hz": 250})
    assert wait_for(lambda: emu.stats()["rate_hz"] == 250.0)
    n = len(got)
    assert wait_for(lambda: len(got) >= n + 100)
    steps = np.diff([s.device_time_ns for s in got[-90:]])  # well after the change
    assert (steps == 4_000_000).all()
    assert drv.health().extra["replies"] == 2


def test_driver_needs_no_replies(fsr_rig):
    emu, drv, got = fsr_rig(driver={"rate_hz": 250}, ignore_commands=True)
    assert wait_for(lambda: len(got) >= 300)
    assert [e["op"] for e in emu.events("command")] == [1, OP_SET_RATE]
    assert emu.stats()["rate_hz"] == 1000.0
    h = drv.health()
    assert h.extra["replies"] == 0 and h.dropped == 0
    assert (np.diff([s.device_time_ns for s in got]) == 1_000_000).all()


# --- user mistakes ----------------------------------------------------------------------------


def test_missing_port_is_a_one_line_error(tmp_path):
    port = str(tmp_path / "ttyACM9")
    with pytest.raises(DeviceError) as e:
        FsrDriver(FsrConfig(port=port)).start(lambda s: None)
    msg = str(e.value)
    assert "\n" not in msg and port in msg and "serial.tools.list_ports" in msg


def test_bad_settings_are_one_line_errors():
    with pytest.raises(DeviceError, match="baudrate"):
        FsrConfig(port="loop://", baudrate=0)
    with pytest.raises(DeviceError, match="port"):
        FsrDriver(FsrConfig(port="nosuchscheme://x")).start(lambda s: None)


def test_not_a_serial_port_names_the_settings():
    with pytest.raises(DeviceError) as e:
        FsrDriver(FsrConfig(port="/dev/null")).start(lambda s: None)
    msg = str(e.value)
    assert "\n" not in msg and "/dev/null" in msg and "baudrate=2000000" in msg


def _open_error(port: str, uid: int | None) -> str:
    """The DeviceError text from opening `port`, as user `uid` in a forked child if given."""
    if uid is None:
        try:
            FsrDriver(FsrConfig(port=port)).start(lambda s: None)
        except DeviceError as e:
            return str(e)
        return "opened"
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: drop root, try the open, report through the pipe
        try:
            os.close(r)
            os.setgroups([])
            os.setgid(uid)
            os.setuid(uid)
            os.write(w, _open_error(port, None).encode())
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        out = f.read().decode()
    os.waitpid(pid, 0)
    return out


def test_permission_denied_suggests_dialout():
    master, slave = pty.openpty()
    try:
        port = os.ttyname(slave)
        if os.geteuid() == 0:  # root opens anything: ask as an unprivileged user
            msg = _open_error(port, 65534)
        else:
            os.chmod(port, 0)
            msg = _open_error(port, None)
        assert "permission denied" in msg and port in msg and "dialout" in msg
    finally:
        os.close(slave)
        os.close(master)


# --- long gaps and restarts, written straight into a pty --------------------------------------


def test_long_gap_and_board_restart_keep_seq_monotonic():
    master, slave = pty.openpty()
    tty.setraw(slave)
    got: list = []
    drv = FsrDriver(FsrConfig(port=os.ttyname(slave)))
    drv.start(got.append)
    try:
        c = np.zeros(20)
        frames = [encode_sample(s, 1_000_000 + s * 1000, c) for s in range(100)]
        # 65 s unplugged at 1 kHz: seq wrapped once unseen; the device clock tells
        frames += [encode_sample(s + 65636, 1_000_000 + (s + 65636) * 1000, c) for s in range(3)]
        # then the board restarts from zero
        frames += [encode_sample(s, s * 1000, c) for s in range(10)]
        for f in frames:
            os.write(master, f)
        assert wait_for(lambda: len(got) >= 111, 5)
    finally:
        drv.stop()
        os.close(slave)
        os.close(master)
    seqs = [s.seq for s in got]
    assert seqs[:100] == list(range(100))
    assert seqs[100:103] == [65636, 65637, 65638]
    assert seqs[103:] == list(range(65639, 65647))  # 2 of 10 spent on noticing the restart
    t_ns = [s.device_time_ns for s in got]
    assert (np.diff(t_ns) > 0).all()
    h = drv.health()
    assert h.extra["device_restarts"] == 1 and h.dropped == 65536
