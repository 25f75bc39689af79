"""Exoskeleton encoders over CAN: codec, calibration, and ExoDriver against emulated nodes on a
python-can virtual bus and behind an slcan adapter emulated on a pty in another process."""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from uvta.drivers.base import DeviceError, Sample
from uvta.drivers.exo import ExoConfig, ExoDriver
from uvta.drivers.exo_assembly import Assembler, NodeWatch
from uvta.drivers.exo_codec import (
    N_JOINTS,
    ExoCalibration,
    decode_heartbeat,
    heartbeat_message,
    node_joints,
    pack_counts,
    pack_pdo,
    unpack_counts,
    unpack_pdo,
)
from uvta.hand import JOINT_NAMES
from uvta.sim.exo_emulator import EmulatorConfig, EmulatorLog, EncoderNodes
from uvta.sim.scene import Scene, SceneConfig
from uvta.sim.slcan_emulator import SlcanEmulator

RATE = 500.0
COUNT = 2 * math.pi / 16384
_channels = itertools.count()


def wait_for(cond: Callable[[], bool], timeout: float = 10.0) -> bool:
    """Poll `cond` until it holds or `timeout` passes."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def expected_angles(counts: np.ndarray, cal: ExoCalibration) -> np.ndarray:
    """The calibration written out literally: direction * (wrap(count / 16384 * 2 pi) - zero)."""
    raw = counts.astype(np.float64) / 16384 * 2 * math.pi
    raw = np.where(raw > math.pi, raw - 2 * math.pi, raw)
    return cal.direction * (raw - cal.zero)


def some_calibration(seed: int) -> ExoCalibration:
    rng = np.random.default_rng(seed)
    return ExoCalibration(rng.uniform(-0.6, 0.6, N_JOINTS), rng.choice([-1.0, 1.0], N_JOINTS))


def log_offset(samples: list[Sample], log: EmulatorLog) -> int:
    """driver seq - emulator index, found by value (the emulator counts from its first SYNC)."""
    rows = {
        (int(c), v.tobytes()): int(i)
        for i, c, v in zip(log.index, log.counter, log.counts, strict=True)
    }
    offsets = {s.seq - rows[(s.payload.sync_counter, s.payload.counts.tobytes())] for s in samples}
    assert len(offsets) == 1
    return offsets.pop()


def check_against_log(
    samples: list[Sample], driver: ExoDriver, log: EmulatorLog, offset: int = 0, since: int = 0
) -> None:
    """Every delivered sample is exactly what the nodes sent; every other period is dropped.

    Emulator row i is driver seq i + `offset`; the driver heard periods from seq `since` on.
    """
    h = driver.health()
    cal = driver.config.calibration
    rows = {int(i) + offset: k for k, i in enumerate(log.index)}
    seqs = [s.seq for s in samples]
    assert seqs == sorted(set(seqs)), "each period delivered once, in order"
    for s in samples:
        k = rows[s.seq]
        assert s.payload.sync_counter == log.counter[k]
        np.testing.assert_array_equal(s.payload.counts, log.counts[k])
        np.testing.assert_allclose(
            s.payload.angles, expected_angles(log.counts[k], cal), rtol=0, atol=1e-12
        )
    final = int(h.extra["next_seq"])  # every seq below this is delivered or dropped
    seq = log.index + offset
    accounted = (seq >= since) & (seq < final)
    complete = set(seq[accounted & log.complete()].tolist())
    assert complete == {s for s in seqs if s < final}
    assert h.dropped == int((accounted & ~log.complete()).sum())
    assert h.received == len(samples)


def run_virtual(
    emu_cfg: EmulatorConfig,
    drv_cfg: ExoConfig,
    scenario: Callable[[EncoderNodes, ExoDriver, list[Sample]], None],
) -> tuple[list[Sample], ExoDriver, EmulatorLog]:
    """Nodes and driver on a fresh virtual channel; `scenario` runs while both are up."""
    channel = f"exo-test-{next(_channels)}"
    drv_cfg.interface, drv_cfg.channel = "virtual", channel
    samples: list[Sample] = []
    with EncoderNodes.on_virtual(channel, emu_cfg) as emu:
        driver = ExoDriver(drv_cfg)
        driver.start(samples.append)
        try:
            scenario(emu, driver, samples)
        finally:
            driver.stop()
        log = emu.log()
    return samples, driver, log


# -- codec -----------------------------------------------------------------------------------

counts14 = st.lists(st.integers(0, 16383), min_size=4, max_size=4)


@given(counts14, st.integers(1, 240))
def test_four_14_bit_counts_round_trip(counts: list[int], counter: int) -> None:
    data = pack_pdo(counter, counts)
    assert len(data) == 8
    assert unpack_pdo(data) == (counter, tuple(counts))
    v = int.from_bytes(data[1:], "little")
    assert [(v >> (14 * k)) & 0x3FFF for k in range(4)] == counts  # slot k in bits 14k..


@given(st.binary(min_size=8, max_size=8), st.integers(1, 6))
def test_arbitrary_8_byte_payloads_never_raise(data: bytes, node: int) -> None:
    counter, counts = unpack_pdo(data)
    assert 0 <= counter <= 255 and all(0 <= c <= 16383 for c in counts)
    asm = Assembler("exo", (1, 2, 3, 4, 5, 6), ExoCalibration(), RATE, 0.05, own_sync=False)
    for t in range(3):
        asm.on_pdo(node, data, t * 1000)
    asm.expire(10**12)


def test_codec_rejects_what_does_not_fit() -> None:
    with pytest.raises(ValueError, match=r"outside 0\.\.16383"):
        pack_counts([0, 16384])
    with pytest.raises(ValueError, match="8 bytes"):
        unpack_pdo(b"\x01\x02")
    assert unpack_counts(pack_counts([5, 9])) == (5, 9, 0, 0)  # node 6: two joints, rest 0


def test_heartbeat_and_node_joint_map() -> None:
    assert decode_heartbeat(heartbeat_message(4).data) == 0x05
    assert heartbeat_message(4).arbitration_id == 0x704
    assert [len(node_joints(n)) for n in range(1, 7)] == [4, 4, 4, 4, 4, 2]
    assert list(itertools.chain(*(node_joints(n) for n in range(1, 7)))) == list(range(22))


@given(st.lists(st.floats(-3.0, 3.0), min_size=22, max_size=22), st.integers(0, 2**16))
def test_calibration_counts_invert_angles(angles: list[float], seed: int) -> None:
    cal = some_calibration(seed)
    q = np.array(angles) * 0.8  # keep direction * q + zero inside (-pi, pi]
    back = cal.angles(cal.counts(q))
    assert np.abs(back - q).max() <= 0.5 * COUNT + 1e-12


# -- calibration file ------------------------------------------------------------------------


def test_calibration_file_round_trip(tmp_path: Path) -> None:
    cal = some_calibration(3)
    cal.dump(tmp_path / "exo.toml")
    back = ExoCalibration.load(tmp_path / "exo.toml")
    np.testing.assert_array_equal(back.zero, cal.zero)
    np.testing.assert_array_equal(back.direction, cal.direction)
    assert np.array_equal(ExoCalibration().direction, np.ones(22))  # default: identity


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("zero = [0.0]\ndirection = [1]\n", "zero has shape (1,), expected (22,)"),
        ("zero = [0.0]\n", "no 'direction'"),
        (f"zero = {[0.0] * 22}\ndirection = {[1] * 21 + [0]}\n", "direction[21] is 0"),
        (f"zero = {[0.0] * 21 + ['a']}\ndirection = {[1] * 22}\n", "zero must be 22 numbers"),
        ("zero = [0.0,\n", "not valid TOML"),
        ('joints = ["thumb_IP"]\n', "joints differ"),
    ],
)
def test_bad_calibration_file_is_one_line(tmp_path: Path, text: str, words: str) -> None:
    path = tmp_path / "exo.toml"
    path.write_text(text)
    with pytest.raises(DeviceError) as err:
        ExoCalibration.load(path)
    assert words in str(err.value) and "\n" not in str(err.value)
    assert str(path) in str(err.value)


def test_missing_calibration_file(tmp_path: Path) -> None:
    with pytest.raises(DeviceError, match="file not found"):
        ExoCalibration.load(tmp_path / "none.toml")


# -- user errors -----------------------------------------------------------------------------


def test_unknown_interface_lists_the_valid_ones() -> None:
    with pytest.raises(DeviceError) as err:
        ExoDriver(ExoConfig(interface="sockcan", channel="can0")).start(lambda s: None)
    text = str(err.value)
    assert "\n" not in text and "interface='sockcan'" in text
    assert "socketcan" in text and "slcan" in text and "virtual" in text


def test_missing_serial_adapter_is_one_line(tmp_path: Path) -> None:
    cfg = ExoConfig(interface="slcan", channel=str(tmp_path / "ttyACM9"))
    with pytest.raises(DeviceError) as err:
        ExoDriver(cfg).start(lambda s: None)
    assert "no such channel" in str(err.value) and "\n" not in str(err.value)


def test_bad_settings_are_refused() -> None:
    with pytest.raises(DeviceError, match="nodes"):
        ExoDriver(ExoConfig(nodes=(1, 7)))
    with pytest.raises(DeviceError, match="rate_hz"):
        ExoDriver(ExoConfig(rate_hz=0))


# -- driver on a virtual bus -----------------------------------------------------------------


def test_decoded_angles_equal_the_sent_counts_through_the_calibration() -> None:
    cal = some_calibration(7)
    emu = EmulatorConfig(seed=4, calibration=cal)  # the exo is mounted as the calibration says
    cfg = ExoConfig(calibration=cal, pdo_timeout_s=0.5)

    def scenario(nodes: EncoderNodes, drv: ExoDriver, samples: list[Sample]) -> None:
        assert wait_for(lambda: len(samples) >= 1000)

    samples, driver, log = run_virtual(emu, cfg, scenario)
    check_against_log(samples, driver, log)
    assert driver.health().dropped == 0 and driver.health().state == "stopped"
    assert [s.seq for s in samples[:3]] == [0, 1, 2]
    assert [s.payload.sync_counter for s in samples[238:242]] == [239, 240, 1, 2]
    stamps = [s.device_time_ns for s in samples]
    assert all(b - a > 0 for a, b in itertools.pairwise(stamps))  # our SYNC send times
    assert all(s.host_arrival_ns >= s.device_time_ns for s in samples)  # type: ignore[operator]
    # Through matching calibrations the angles are the scene's joints to within 1.5 counts.
    scene = Scene(SceneConfig(seed=4))
    rows = {int(i): k for k, i in enumerate(log.index)}
    for s in samples[::97]:
        truth = scene.joints(float(log.t[rows[s.seq]]))
        assert np.abs(s.payload.angles - truth).max() <= 1.5 * COUNT + 1e-9


def test_adapter_generated_sync() -> None:
    def scenario(nodes: EncoderNodes, drv: ExoDriver, samples: list[Sample]) -> None:
        nodes.generate_sync(RATE)
        assert wait_for(lambda: len(samples) >= 600)
        nodes.drop_next(5, 3)  # three periods without node 5
        assert wait_for(lambda: drv.health().dropped == 3)
        assert wait_for(lambda: len(samples) >= 800)

    cfg = ExoConfig(send_sync=False, pdo_timeout_s=0.5)
    samples, driver, log = run_virtual(EmulatorConfig(seed=1), cfg, scenario)
    check_against_log(samples, driver, log)
    assert driver.health().extra["node5_missed"] == 3
    assert all(s.device_time_ns is None for s in samples)


def test_adapter_sync_joined_mid_stream() -> None:
    channel = f"exo-test-{next(_channels)}"
    samples: list[Sample] = []
    with EncoderNodes.on_virtual(channel, EmulatorConfig(seed=9)) as nodes:
        nodes.generate_sync(RATE)
        time.sleep(0.7)  # the adapter has been counting for a while: its counter wrapped
        driver = ExoDriver(ExoConfig("virtual", channel, send_sync=False, pdo_timeout_s=0.5))
        driver.start(samples.append)
        try:
            assert wait_for(lambda: len(samples) >= 300)
        finally:
            driver.stop()
        log = nodes.log()
    offset = log_offset(samples, log)
    assert offset % 240 == 0 and offset < 0  # the driver numbers from the first counter heard
    check_against_log(samples, driver, log, offset, since=samples[0].seq)
    h = driver.health()
    assert h.dropped == 0 and h.extra.get("partial_first_period", 0) <= 1


def test_silent_node_is_named_dropped_exactly_and_recovers() -> None:
    seen: dict[str, float] = {}

    def scenario(nodes: EncoderNodes, drv: ExoDriver, samples: list[Sample]) -> None:
        assert wait_for(lambda: len(samples) >= 200)
        assert drv.health().state == "running"
        t0 = time.monotonic()
        nodes.silence(3, 1.0)
        name = "node 3 (index_DIP..middle_PIP) silent: no PDO for"
        assert wait_for(lambda: name in drv.health().message, timeout=5.0)
        seen["pdo"] = time.monotonic() - t0
        assert drv.health().state == "degraded"
        assert drv.health().extra["silent_nodes"] == "3"
        assert wait_for(lambda: "no heartbeat for" in drv.health().message, timeout=5.0)
        seen["heartbeat"] = time.monotonic() - t0
        seen["dropped while silent"] = drv.health().dropped  # periods expire as they go
        assert wait_for(lambda: drv.health().state == "running", timeout=5.0)
        seen["recovered"] = time.monotonic() - t0
        n = len(samples)
        assert wait_for(lambda: len(samples) >= n + 200)

    cfg = ExoConfig(pdo_timeout_s=0.1, heartbeat_timeout_s=0.5)
    emu = EmulatorConfig(seed=2, heartbeat_hz=5.0)
    samples, driver, log = run_virtual(emu, cfg, scenario)
    assert JOINT_NAMES[8] == "index_DIP" and JOINT_NAMES[11] == "middle_PIP"
    assert seen["pdo"] < 0.1 + 0.5  # the PDO timeout plus slack for a loaded machine
    assert 0.5 - 0.2 < seen["heartbeat"] < 0.5 + 0.5
    assert 1.0 <= seen["recovered"] < 1.0 + 1.0
    assert seen["dropped while silent"] >= 0.1 * RATE
    check_against_log(samples, driver, log)
    missed = int((~log.answered[:, 2]).sum())
    assert 0.8 * RATE < missed < 1.2 * RATE  # about one second of periods
    h = driver.health()
    assert h.dropped == missed == h.extra["node3_missed"]
    assert h.message == ""


def test_duplicate_pdo_counted_not_delivered_twice() -> None:
    def scenario(nodes: EncoderNodes, drv: ExoDriver, samples: list[Sample]) -> None:
        assert wait_for(lambda: len(samples) >= 100)
        nodes.duplicate_next(2)  # arrives while its period is still filling
        nodes.duplicate_next(6)  # arrives after its period was delivered
        assert wait_for(lambda: drv.health().extra.get("duplicate_pdos") == 2)
        n = len(samples)
        assert wait_for(lambda: len(samples) >= n + 50)

    samples, driver, log = run_virtual(EmulatorConfig(), ExoConfig(pdo_timeout_s=0.5), scenario)
    check_against_log(samples, driver, log)
    assert driver.health().dropped == 0
    assert driver.health().extra["duplicate_pdos"] == 2


def test_error_frame_counted_and_named() -> None:
    def scenario(nodes: EncoderNodes, drv: ExoDriver, samples: list[Sample]) -> None:
        assert wait_for(lambda: len(samples) >= 50)
        nodes.send_error_frame(0x040)  # CAN_ERR_BUSOFF
        nodes.send_error_frame(0x008 | 0x080)  # protocol violation, bus error
        assert wait_for(lambda: drv.health().extra.get("error_frames") == 2)
        assert "bus error frame" in drv.health().message

    samples, driver, log = run_virtual(EmulatorConfig(), ExoConfig(pdo_timeout_s=0.5), scenario)
    extra = driver.health().extra
    assert extra["error_frames bus-off"] == 1
    assert extra["error_frames protocol violation, bus error"] == 1
    check_against_log(samples, driver, log)


def test_no_sync_from_the_adapter_is_reported() -> None:
    def scenario(nodes: EncoderNodes, drv: ExoDriver, samples: list[Sample]) -> None:
        assert wait_for(lambda: "no PDO from any node" in drv.health().message, timeout=5.0)
        assert drv.health().state == "degraded"

    run_virtual(EmulatorConfig(), ExoConfig(send_sync=False), scenario)


def test_stop_is_safe_twice_and_counts_cpu() -> None:
    running: list[float] = []

    def scenario(nodes: EncoderNodes, drv: ExoDriver, samples: list[Sample]) -> None:
        assert wait_for(lambda: len(samples) >= 100)
        # thread CPU time is counted in clock ticks (10 ms): wait until one has passed
        assert wait_for(lambda: drv.health().cpu_s > 0, timeout=20.0)
        running.append(drv.health().cpu_s)

    _, driver, _ = run_virtual(EmulatorConfig(), ExoConfig(), scenario)
    driver.stop()
    h = driver.health()
    # the threads have exited: their CPU time is kept, not lost with them
    assert h.state == "stopped" and h.cpu_s >= running[0] > 0


# -- driver over slcan, adapter in another process -------------------------------------------


def _slcan_config(channel: str, **kw: object) -> ExoConfig:
    return ExoConfig(
        interface="slcan",
        channel=channel,
        rate_hz=RATE,
        bus_kwargs={"sleep_after_open": 0},  # a pty needs no settling time
        **kw,  # type: ignore[arg-type]
    )


def test_slcan_at_500_hz_matches_the_sent_log(tmp_path: Path) -> None:
    cal = some_calibration(11)
    samples: list[Sample] = []
    with SlcanEmulator(tmp_path, EmulatorConfig(seed=5, calibration=cal)) as emu:
        driver = ExoDriver(_slcan_config(emu.channel, calibration=cal, pdo_timeout_s=0.5))
        driver.start(samples.append)
        try:
            assert wait_for(lambda: len(samples) >= 3 * RATE, timeout=20.0)
        finally:
            driver.stop()
        log = emu.log()
        stats = emu.stats()
    check_against_log(samples, driver, log)
    h = driver.health()
    assert h.dropped == 0 and h.extra.get("send_errors", 0) == 0
    assert stats.get("overflow_drops", 0) == 0
    assert stats["cmd O"] >= 1 and stats["cmd C"] >= 1  # python-can opened and closed it


def test_slcan_adapter_sync_and_faults(tmp_path: Path) -> None:
    samples: list[Sample] = []
    with SlcanEmulator(tmp_path, EmulatorConfig(seed=6)) as emu:
        driver = ExoDriver(_slcan_config(emu.channel, send_sync=False, pdo_timeout_s=0.5))
        driver.start(samples.append)
        try:
            emu.generate_sync(RATE)
            assert wait_for(lambda: len(samples) >= 300)
            emu.duplicate_next(1)
            emu.drop_next(4, 5)
            assert wait_for(lambda: driver.health().dropped == 5)
            n = len(samples)
            assert wait_for(lambda: len(samples) >= n + 300)
        finally:
            driver.stop()
        log = emu.log()
    check_against_log(samples, driver, log)
    assert driver.health().extra["duplicate_pdos"] == 1
    assert driver.health().extra["node4_missed"] == 5


def test_slcan_adapter_unplugged_and_replugged(tmp_path: Path) -> None:
    link = tmp_path / "ttyEXO"  # like a udev /dev/serial/by-id link, re-pointed on replug
    samples: list[Sample] = []
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    first = SlcanEmulator(tmp_path / "a")
    with first.start(), SlcanEmulator(tmp_path / "b", EmulatorConfig(seed=8)) as second:
        link.symlink_to(first.channel)
        driver = ExoDriver(_slcan_config(str(link), reconnect_s=0.1, pdo_timeout_s=0.5))
        driver.start(samples.append)
        try:
            assert wait_for(lambda: len(samples) >= 200)
            first.close()  # unplugged: the pty goes away
            assert wait_for(lambda: driver.health().state == "reconnecting")
            assert "bus lost" in driver.health().message
            n = len(samples)
            link.unlink()
            link.symlink_to(second.channel)
            assert wait_for(lambda: driver.health().reconnects == 1)
            assert wait_for(lambda: len(samples) >= n + 200)
            assert driver.health().state == "running"
        finally:
            driver.stop()
        log = second.log()
    after = samples[n:]
    assert [s.seq for s in after] == sorted({s.seq for s in after})
    # The new adapter counts periods from its first SYNC: same values, seq offset by k * 240.
    offset = log_offset(after, log)
    assert offset % 240 == 0 and offset > 0


def test_a_starved_reader_keeps_answers_waiting_in_its_buffer() -> None:
    """The reader wakes 200 ms late: periods whose answers are queued must still complete."""
    asm = Assembler("exo", (1, 2, 3, 4, 5, 6), ExoCalibration(), RATE, 0.05, own_sync=True)
    period = round(1e9 / RATE)
    for seq in range(100):
        asm.on_sync(seq, seq * period)
    late = 100 * period + 200_000_000  # everything below is read only now
    got = []
    for seq in range(100):
        for node in range(1, 7):
            got += asm.on_pdo(node, pack_pdo(seq % 240 + 1, [seq % 16384] * 4), late)
        asm.expire(late, idle=False)  # frames still waiting: the clock must not drop them
    assert [s.seq for s in got] == list(range(100))
    assert asm.dropped == 0


def test_a_stalled_adapter_delivers_its_answers_late_and_nothing_is_dropped() -> None:
    """The adapter (or the host) stalls 200 ms with the SYNCs already sent: the bus is quiet,
    the reader idle, then every answer arrives at once. They must all still count."""
    asm = Assembler("exo", (1, 2, 3, 4, 5, 6), ExoCalibration(), RATE, 0.05, own_sync=True)
    period = round(1e9 / RATE)
    for seq in range(100):
        asm.on_sync(seq, seq * period)
    for t in range(0, 200 * 10**6, 10**7):  # the reader's 10 ms checks on an idle bus
        asm.expire(100 * period + t, idle=True)
    late = 100 * period + 200_000_000
    got = []
    for seq in range(100):
        for node in range(1, 7):
            got += asm.on_pdo(node, pack_pdo(seq % 240 + 1, [seq % 16384] * 4), late)
    assert [s.seq for s in got] == list(range(100))
    assert asm.dropped == 0


def test_a_bus_quiet_past_the_stall_limit_loses_its_pending_periods() -> None:
    asm = Assembler(
        "exo", (1, 2, 3, 4, 5, 6), ExoCalibration(), RATE, 0.05, own_sync=True, stall_s=0.3
    )
    period = round(1e9 / RATE)
    for seq in range(100):
        asm.on_sync(seq, seq * period)
    asm.expire(290_000_000, idle=True)
    assert asm.dropped == 0  # the first period began 0.29 s ago: within the stall limit
    asm.expire(100 * period + 310_000_000, idle=True)
    assert asm.dropped == 100  # every period began more than 0.3 s ago
    assert asm.on_pdo(1, pack_pdo(1, [0] * 4), 100 * period + 320_000_000) == []


def test_a_reader_more_than_240_periods_behind_keeps_each_answer_on_its_period() -> None:
    """The SYNC counter wraps every 240 periods: a reader 0.6 s late (300 periods) must
    still put every answer on the period it answered, not on the newest with its counter."""
    asm = Assembler("exo", (1, 2, 3, 4, 5, 6), ExoCalibration(), RATE, 0.05, own_sync=True)
    period = round(1e9 / RATE)
    for seq in range(300):
        asm.on_sync(seq, seq * period)
    late = 300 * period
    got = []
    for seq in range(300):
        for node in range(1, 7):
            if node == 3 and seq in (10, 11):  # the adapter lost two of node 3's answers
                continue
            got += asm.on_pdo(node, pack_pdo(seq % 240 + 1, [seq % 16384] * 4), late)
        asm.expire(late, idle=False)
    assert [s.seq for s in got] == [s for s in range(300) if s not in (10, 11)]
    assert all((s.payload.counts[:2] == s.seq % 16384).all() for s in got)
    assert asm.stats["duplicate_pdos"] == 0


def test_a_silent_node_still_expires_while_the_others_stream() -> None:
    asm = Assembler("exo", (1, 2, 3, 4, 5, 6), ExoCalibration(), RATE, 0.05, own_sync=True)
    period = round(1e9 / RATE)
    for seq in range(200):
        asm.on_sync(seq, seq * period)
        for node in range(1, 6):  # node 6 is silent
            asm.on_pdo(node, pack_pdo(seq % 240 + 1, [0] * 4), seq * period + 100_000)
        asm.expire(seq * period + 100_000, idle=False)
    # periods more than 50 ms (25 periods) behind the newest answer are given up
    assert 200 - 26 <= asm.dropped <= 200 - 24


def test_silent_nodes_are_named_in_one_line_and_a_missing_heartbeat_is_not_a_last_one():
    watch = NodeWatch(range(1, 7), pdo_timeout_s=0.05, hb_timeout_s=3.0, own_sync=True)
    start = watch._start
    lines = watch.problems(start + 200_000_000, None)  # nobody answered for 0.2 s
    assert len(lines) == 1, lines
    assert lines[0].startswith("nodes 1, 2, 3, 4, 5, 6 silent: no PDO for 0.20 s")
    assert lines[0].endswith("no heartbeat yet") and "last heartbeat" not in lines[0]
    for n in range(1, 7):
        watch.pdo(n, start + 250_000_000)
        watch.heartbeat(n, 0x05, start + 250_000_000)
    watch.pdo(1, start + 400_000_000)
    (line,) = watch.problems(start + 400_000_000, start + 400_000_000)
    assert line.startswith("nodes 2, 3, 4, 5, 6 silent:") and "last heartbeat 0.1 s ago" in line
    assert watch.silent == [2, 3, 4, 5, 6]
