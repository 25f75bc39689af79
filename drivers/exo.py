"""Exoskeleton encoders over CAN: the SYNC/TPDO codec, the calibration and `ExoDriver`.

Wire protocol (DESIGN.md section 3): the host sends SYNC (COB-ID 0x080, one byte: the CANopen
SYNC counter, 1..240 then back to 1); each node n answers TPDO1 on 0x180+n with byte 0 = the
counter it latched and bytes 1-7 = a 56-bit little-endian integer of four 14-bit counts. Nodes
send a heartbeat on 0x700+n at 1 Hz. Node n carries joints 4(n-1).. in Sharpa order.

Sample times: with `send_sync` the driver stamps `device_time_ns` with the host clock at the
moment it hands the SYNC to the bus (the encoders have no clock of their own; this is when
they latched, up to the bus latency); when an adapter generates SYNC it is None.
"""

from __future__ import annotations

import collections
import contextlib
import math
import re
import select
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
from can.interfaces.slcan import slcanBus

from drivers.base import Device, DeviceError, ExoReading, Sample, SampleSink, monotonic_ns

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - 3.10 only
    import tomli as tomllib

SYNC_ID = 0x080
TPDO1_BASE = 0x180
HEARTBEAT_BASE = 0x700
NODES = (1, 2, 3, 4, 5, 6)
N_JOINTS = 22
COUNTS_PER_TURN = 1 << 14
SYNC_COUNTER_MAX = 240  # CANopen "synchronous counter overflow value": counts 1..240
NMT_OPERATIONAL = 0x05
NMT_STATES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational", 0x7F: "pre-operational"}
_MASK14 = COUNTS_PER_TURN - 1
_RAD_PER_COUNT = 2.0 * math.pi / COUNTS_PER_TURN


def wrap_angle(x: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to (-pi, pi]."""
    return math.pi - np.mod(math.pi - np.asarray(x, dtype=np.float64), 2.0 * math.pi)


_COUNT_ANGLE = wrap_angle(np.arange(COUNTS_PER_TURN) * _RAD_PER_COUNT)  # count -> wrapped rad


def node_joints(node: int) -> range:
    """Joint indices (Sharpa order) carried by encoder node `node` (1..6)."""
    if node not in NODES:
        raise ValueError(f"node {node} is not an encoder node; expected 1..6")
    first = 4 * (node - 1)
    return range(first, min(first + 4, N_JOINTS))


def pack_counts(counts: Sequence[int]) -> bytes:
    """The 7-byte little-endian field holding up to four 14-bit counts (missing slots are 0)."""
    if len(counts) > 4:
        raise ValueError(f"a TPDO holds at most 4 counts, got {len(counts)}")
    value = 0
    for k, c in enumerate(counts):
        if not 0 <= c <= _MASK14:
            raise ValueError(f"count {c} in slot {k} is outside 0..16383")
        value |= int(c) << (14 * k)
    return value.to_bytes(7, "little")


def unpack_counts(field7: bytes) -> tuple[int, int, int, int]:
    """The four 14-bit counts of a 7-byte TPDO field."""
    v = int.from_bytes(field7[:7], "little")
    return v & _MASK14, (v >> 14) & _MASK14, (v >> 28) & _MASK14, (v >> 42) & _MASK14


def pack_pdo(counter: int, counts: Sequence[int]) -> bytes:
    """The 8 data bytes of a TPDO1: SYNC counter, then the packed counts."""
    if not 0 <= counter <= 255:
        raise ValueError(f"SYNC counter {counter} does not fit one byte")
    return bytes((counter,)) + pack_counts(counts)


def unpack_pdo(data: bytes | bytearray) -> tuple[int, tuple[int, int, int, int]]:
    """(SYNC counter, four counts) of a TPDO1 payload; ValueError unless it is 8 bytes."""
    if len(data) != 8:
        raise ValueError(f"TPDO1 carries 8 bytes, got {len(data)}")
    return data[0], unpack_counts(bytes(data[1:8]))


def next_sync_counter(counter: int) -> int:
    """The SYNC counter after `counter` (1..240, wrapping back to 1)."""
    return counter % SYNC_COUNTER_MAX + 1


def sync_message(counter: int) -> can.Message:
    """The SYNC frame carrying `counter`."""
    return can.Message(arbitration_id=SYNC_ID, data=bytes((counter,)), is_extended_id=False)


def pdo_message(node: int, counter: int, counts: Sequence[int]) -> can.Message:
    """The TPDO1 frame of `node` answering the SYNC with `counter`."""
    return can.Message(
        arbitration_id=TPDO1_BASE + node, data=pack_pdo(counter, counts), is_extended_id=False
    )


def heartbeat_message(node: int, state: int = NMT_OPERATIONAL) -> can.Message:
    """The heartbeat frame of `node` reporting NMT `state`."""
    return can.Message(
        arbitration_id=HEARTBEAT_BASE + node, data=bytes((state,)), is_extended_id=False
    )


def decode_heartbeat(data: bytes | bytearray) -> int:
    """The NMT state byte of a heartbeat (the toggle bit 7 is masked off)."""
    if len(data) < 1:
        raise ValueError("a heartbeat carries one byte, got none")
    return data[0] & 0x7F


@dataclass(eq=False)
class ExoCalibration:
    """Per-joint encoder zero offsets (rad) and directions (+1/-1), Sharpa order."""

    zero: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    direction: np.ndarray = field(default_factory=lambda: np.ones(N_JOINTS))

    def __post_init__(self) -> None:
        self.zero = _checked_zero(self.zero, "zero")
        self.direction = _checked_direction(self.direction, "direction")

    def angles(self, counts: np.ndarray) -> np.ndarray:
        """Joint angles (rad) of 22 raw counts."""
        return self.direction * (_COUNT_ANGLE[np.asarray(counts, dtype=np.intp)] - self.zero)

    def counts(self, angles: np.ndarray) -> np.ndarray:
        """The 22 counts (uint16) that read as `angles`, to the nearest count."""
        raw = self.direction * np.asarray(angles, dtype=np.float64) + self.zero
        return (np.rint(raw / _RAD_PER_COUNT).astype(np.int64) % COUNTS_PER_TURN).astype(np.uint16)

    @classmethod
    def load(cls, path: str | Path) -> ExoCalibration:
        """Read a calibration TOML file (`zero`, `direction`, optional `joints`)."""
        where = f"calibration={path}"
        try:
            with open(path, "rb") as f:
                doc = tomllib.load(f)
        except FileNotFoundError:
            raise DeviceError("exo", where, "file not found", "check the path") from None
        except OSError as e:
            raise DeviceError(
                "exo", where, f"cannot read: {e.strerror}", "check the path"
            ) from None
        except tomllib.TOMLDecodeError as e:
            raise DeviceError("exo", where, f"not valid TOML: {e}", "fix the syntax") from None
        joints = doc.get("joints")
        if joints is not None and tuple(joints) != _joint_names():
            raise DeviceError(
                "exo", where, "joints differ from the Sharpa reference order",
                "list drivers.scene.JOINT_NAMES in order, or leave 'joints' out",
            )  # fmt: skip
        for key in ("zero", "direction"):
            if key not in doc:
                raise DeviceError("exo", where, f"no '{key}' array", f"add {key} = [22 values]")
        try:
            return cls(zero=doc["zero"], direction=doc["direction"])
        except ValueError as e:
            raise DeviceError(
                "exo", where, str(e), "give one value per joint, Sharpa order"
            ) from None

    def dump(self, path: str | Path) -> None:
        """Write this calibration as a TOML file `load` reads back exactly."""
        names = ", ".join(f'"{n}"' for n in _joint_names())
        zero = ", ".join(repr(float(z)) for z in self.zero)
        direction = ", ".join(str(int(d)) for d in self.direction)
        Path(path).write_text(
            "# Exoskeleton encoder calibration:\n"
            "# angle = direction * (wrap(count / 16384 * 2 pi) - zero), Sharpa joint order.\n"
            f"joints = [{names}]\nzero = [{zero}]  # rad\ndirection = [{direction}]\n"
        )


def _joint_names() -> tuple[str, ...]:
    from drivers.scene import JOINT_NAMES  # here, not at the top: the scene pulls in scipy

    return JOINT_NAMES


def _checked_zero(values: Any, name: str) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 22 numbers") from None
    if arr.shape != (N_JOINTS,):
        raise ValueError(f"{name} has shape {arr.shape}, expected ({N_JOINTS},)")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ValueError(f"{name}[{bad[0]}] is {arr[bad[0]]}, expected a finite angle")
    return arr


def _checked_direction(values: Any, name: str) -> np.ndarray:
    arr = _checked_zero(values, name)
    bad = np.flatnonzero(np.abs(arr) != 1.0)
    if bad.size:
        raise ValueError(f"{name}[{bad[0]}] is {arr[bad[0]]:g}, expected +1 or -1")
    return arr


@dataclass
class ExoConfig:
    """How to reach the exoskeleton's CAN bus and how to read it."""

    interface: str = "socketcan"  # any python-can interface name: slcan, pcan, kvaser, virtual
    channel: str = "can0"
    bitrate: int = 1_000_000
    rate_hz: float = 500.0
    send_sync: bool = True  # False: the adapter generates SYNC, group PDOs by their counter
    nodes: tuple[int, ...] = NODES
    heartbeat_timeout_s: float | None = 2.5  # None: the nodes send no heartbeat
    pdo_timeout_s: float = 0.05
    calibration: ExoCalibration = field(default_factory=ExoCalibration)
    stream: str = "exo"
    # Passed to the python-can bus, e.g. slcan: {"tty_baudrate": 115200, "sleep_after_open": 0.1}
    # (python-can waits 2 s after opening a serial adapter unless told otherwise).
    bus_kwargs: dict[str, Any] = field(default_factory=dict)
    reconnect_s: float = 0.5  # pause between attempts to reopen a failed bus


class _Pending:
    """One SYNC period being filled by the nodes' answers."""

    __slots__ = ("counts", "mask", "start_ns", "sync_ns")

    def __init__(self, start_ns: int, sync_ns: int | None) -> None:
        self.counts = [0] * N_JOINTS
        self.mask = 0
        self.start_ns = start_ns
        self.sync_ns = sync_ns


class Assembler:
    """Groups TPDOs by SYNC period into complete samples; counts what goes missing.

    A period ends delivered (every expected node answered) or dropped (a later period
    completed first, or `timeout_s` passed); periods are finalized in seq order. seq is the
    unwrapped SYNC counter: counter = seq % 240 + 1.
    """

    def __init__(
        self,
        stream: str,
        nodes: Sequence[int],
        calibration: ExoCalibration,
        rate_hz: float,
        timeout_s: float,
        own_sync: bool,
    ) -> None:
        self._stream = stream
        self._nodes = tuple(nodes)
        self._expected = sum(1 << n for n in nodes)
        self._angles = calibration.angles
        self._period_ns = 1e9 / rate_hz
        self._timeout_ns = round(timeout_s * 1e9)
        self._own_sync = own_sync
        self._pending: dict[int, _Pending] = {}
        self._head: int | None = None  # newest seq known
        self._head_ns = 0
        self.final: int | None = None  # every seq below this is delivered or dropped
        self._anchor: int | None = None  # adapter SYNC: the period we first heard, maybe partly
        self._node_seq = dict.fromkeys(NODES, -1)
        self.delivered = 0
        self.dropped = 0
        self.any_pdo_ns: int | None = None
        self.last_delivered_ns: int | None = None
        self.stats: collections.Counter[str] = collections.Counter()

    def on_sync(self, seq: int, sent_ns: int) -> None:
        """Our own SYNC number `seq` went out at `sent_ns`."""
        self._pending[seq] = _Pending(sent_ns, sent_ns)
        self._advance_head(seq, sent_ns)

    def on_foreign_sync(self, counter: int, now: int) -> None:
        """Another master's SYNC was seen on the bus (adapter-generated SYNC)."""
        seq = self._seq_of(counter, now)
        late = seq is None or (self.final is not None and seq < self.final)
        if not late and seq not in self._pending:
            self._pending[seq] = _Pending(now, None)
            self._advance_head(seq, now)

    def on_pdo(self, node: int, data: bytes | bytearray, now: int) -> list[Sample]:
        """Take one TPDO1 payload (8 bytes); returns the sample it completed, if any."""
        seq = self._seq_of(data[0], now)
        if seq is None:
            return []
        self.any_pdo_ns = now
        last = self._node_seq[node]
        if seq == last:
            self.stats["duplicate_pdos"] += 1
            return []
        if seq < last or seq < (self.final if self.final is not None else seq):
            self.stats["late_pdos"] += 1
            return []
        if not (self._expected >> node) & 1:
            self.stats["unexpected_node_pdos"] += 1
            return []
        self._node_seq[node] = seq
        p = self._pending.get(seq)
        if p is None:  # first answer for a period whose SYNC we did not see
            p = self._pending[seq] = _Pending(now, None)
            self._advance_head(seq, now)
        v = int.from_bytes(data[1:8], "little")
        c, b = p.counts, 4 * (node - 1)
        c[b] = v & _MASK14
        c[b + 1] = (v >> 14) & _MASK14
        if node < 6:  # node 6 carries two joints; its other slots are unused
            c[b + 2] = (v >> 28) & _MASK14
            c[b + 3] = (v >> 42) & _MASK14
        p.mask |= 1 << node
        if p.mask != self._expected:
            return []
        self._drop_below(seq)
        del self._pending[seq]
        self.final = seq + 1
        self.delivered += 1
        self.last_delivered_ns = now
        counts = np.array(c, dtype=np.uint16)
        reading = ExoReading(angles=self._angles(counts), counts=counts, sync_counter=data[0])
        return [Sample(self._stream, seq, p.sync_ns, now, reading)]

    def expire(self, now: int) -> None:
        """Drop periods still incomplete `timeout_s` after they began."""
        while self._pending:
            seq = min(self._pending)
            if now - self._pending[seq].start_ns <= self._timeout_ns:
                return
            self._drop_below(seq + 1)

    def _advance_head(self, seq: int, t_ns: int) -> None:
        if self.final is None:
            self.final = seq
        if self._head is None or seq > self._head:
            self._head, self._head_ns = seq, t_ns

    def _seq_of(self, counter: int, now: int) -> int | None:
        """The unwrapped seq of a SYNC counter seen at `now` (None for an invalid counter)."""
        if not 1 <= counter <= SYNC_COUNTER_MAX:
            self.stats["bad_counters"] += 1
            return None
        idx = counter - 1
        head = self._head
        if head is None:
            if self._own_sync:  # before our first SYNC: an answer to someone else's
                self.stats["stray_pdos"] += 1
                return None
            self._anchor = idx
            return idx
        if self._own_sync:  # the most recent SYNC we sent with this counter
            return head - (head - idx) % SYNC_COUNTER_MAX
        # Adapter SYNC: the candidate nearest to how many periods have passed since the head.
        step = (idx - head) % SYNC_COUNTER_MAX
        expected = (now - self._head_ns) / self._period_ns
        k = max(-1, round((expected - step) / SYNC_COUNTER_MAX))
        return head + step + SYNC_COUNTER_MAX * k

    def _drop_below(self, seq: int) -> None:
        """Finalize every period before `seq` as dropped, noting which nodes were missing."""
        if self.final is None or seq <= self.final:
            return
        lost = empty = seq - self.final
        for s in sorted(k for k in self._pending if k < seq):
            missing = self._expected & ~self._pending.pop(s).mask
            if s == self._anchor:  # joined mid-period: its earlier answers were never ours
                self.stats["partial_first_period"] += 1
                lost -= 1
                missing = 0
            for n in self._nodes:
                if (missing >> n) & 1:
                    self.stats[f"node{n}_missed"] += 1
            empty -= 1
        if empty:  # periods no node answered at all
            self.stats["unanswered_syncs"] += empty
            for n in self._nodes:
                self.stats[f"node{n}_missed"] += empty
        self.dropped += lost
        self.final = seq


class NodeWatch:
    """Per-node PDO and heartbeat ages: who is silent, in one line each."""

    def __init__(
        self,
        nodes: Sequence[int],
        pdo_timeout_s: float,
        hb_timeout_s: float | None,
        own_sync: bool,
    ) -> None:
        self._nodes = tuple(nodes)
        self._pdo_timeout = round(pdo_timeout_s * 1e9)
        self._hb_timeout = None if hb_timeout_s is None else round(hb_timeout_s * 1e9)
        names = _joint_names()
        self._who = {
            n: f"node {n} ({names[node_joints(n)[0]]}..{names[node_joints(n)[-1]]})" for n in NODES
        }
        self._own_sync = own_sync
        self._start = monotonic_ns()
        self._pdo = dict.fromkeys(NODES, self._start)
        self._hb = dict.fromkeys(NODES, self._start)
        self._nmt: dict[int, int] = {}
        self.silent: list[int] = []

    def pdo(self, node: int, now: int) -> None:
        """Node `node` sent a TPDO at `now`."""
        self._pdo[node] = now

    def heartbeat(self, node: int, state: int, now: int) -> None:
        """Node `node` sent a heartbeat with NMT `state` at `now`."""
        self._hb[node] = now
        self._nmt[node] = state

    def problems(self, now: int, any_pdo_ns: int | None) -> list[str]:
        """One line per node that is silent or not operational; updates `silent`."""
        out, silent = [], []
        for n in self._nodes:
            pdo_age, hb_age = now - self._pdo[n], now - self._hb[n]
            if self._own_sync:
                pdo_silent = pdo_age > self._pdo_timeout
            else:  # no SYNC of ours to expect answers to: compare with the other nodes
                pdo_silent = (any_pdo_ns or 0) - self._pdo[n] > self._pdo_timeout
            hb_silent = self._hb_timeout is not None and hb_age > self._hb_timeout
            who = self._who[n]
            if pdo_silent or hb_silent:
                silent.append(n)
                hb = f"{hb_age / 1e9:.1f} s"
                hb = f"no heartbeat for {hb}" if hb_silent else f"last heartbeat {hb} ago"
                out.append(f"{who} silent: no PDO for {pdo_age / 1e9:.2f} s, {hb}")
            elif self._nmt.get(n, NMT_OPERATIONAL) != NMT_OPERATIONAL:
                state = NMT_STATES.get(self._nmt[n], f"0x{self._nmt[n]:02x}")
                out.append(f"{who} reports NMT state {state}")
        quiet = now - (any_pdo_ns or self._start)
        if not self._own_sync and quiet > self._pdo_timeout:
            out.insert(
                0, f"no PDO from any node for {quiet / 1e9:.2f} s (is the adapter sending SYNC?)"
            )
        self.silent = silent
        return out


_ERROR_CLASSES = (
    (0x001, "TX timeout"), (0x002, "lost arbitration"), (0x004, "controller problem"),
    (0x008, "protocol violation"), (0x010, "transceiver problem"), (0x020, "no ACK"),
    (0x040, "bus-off"), (0x080, "bus error"), (0x100, "controller restarted"),
)  # fmt: skip


def bus_error_name(error_class: int) -> str:
    """Names of the error classes set in an error frame's id (SocketCAN's CAN_ERR_* bits)."""
    names = [name for bit, name in _ERROR_CLASSES if error_class & bit]
    return ", ".join(names) or "error frame"


class BulkSlcanBus(slcanBus):
    """python-can's slcan bus with a bulk line reader.

    The stock reader does one `read(1)` (a select and a read) per byte: at 500 Hz that is
    ~80k byte reads a second and ~70% of a core. This one reads what the port holds, splits
    it on CR / BEL and queues the lines where python-can's own `_recv_internal` looks first;
    the frame parsing, commands and sending stay python-can's.
    """

    def _read(self, timeout: float | None) -> str | None:
        port, buf = self.serialPortOrig, self._buffer
        deadline = None if timeout is None else time.monotonic() + timeout
        with can.exceptions.error_check("Could not read from serial device"):
            while True:
                end = max(buf.rfind(b"\r"), buf.rfind(b"\a")) + 1
                if end:
                    lines = _slcan_lines(buf[:end].decode("ascii", "replace"))
                    del buf[:end]
                    for line in lines[1:]:
                        self._queue.put_nowait(line)
                    return lines[0]
                wait = None if deadline is None else max(0.0, deadline - time.monotonic())
                if select.select([port.fileno()], [], [], wait)[0]:
                    buf += port.read(port.in_waiting or 1)
                elif deadline is not None and time.monotonic() >= deadline:
                    return None


_slcan_lines = re.compile(r"[^\r\a]*[\r\a]").findall


_SYNC_CATCH_UP = 25  # periods of SYNC a starved sender may still send late (50 ms at 500 Hz)


class ExoDriver(Device):
    """Reads the 22 exoskeleton joints over CAN, one sample per SYNC period."""

    def __init__(self, config: ExoConfig | None = None) -> None:
        self.config = cfg = config or ExoConfig()
        super().__init__(cfg.stream)
        self._name = f"exo {cfg.interface}:{cfg.channel}"
        _validate(cfg, self._name)
        self._bus: can.BusABC | None = None
        self._bus_ok = threading.Event()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._sent: collections.deque[tuple[int, int]] = collections.deque()
        self._stats: collections.Counter[str] = collections.Counter()
        self._last_error = ""
        self._last_error_ns = 0

    def start(self, sink: SampleSink) -> None:
        """Open the bus and deliver one `ExoReading` sample per answered SYNC period."""
        if self._threads:
            raise RuntimeError("ExoDriver already started")
        self._bus = self._open_bus()
        self._bus_ok.set()
        self._stop.clear()
        self._sent.clear()
        self._note(state="running", message="")
        self._threads = [threading.Thread(target=self._read_loop, args=(sink,), daemon=True)]
        if self.config.send_sync:
            self._threads.append(threading.Thread(target=self._sync_loop, daemon=True))
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        """Stop sending SYNC and reading, and shut the bus down; safe to call twice."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        self._threads = []
        self._close_bus()
        self._note(state="stopped")

    def _open_bus(self) -> can.BusABC:
        cfg = self.config
        if cfg.interface not in can.interfaces.VALID_INTERFACES:
            valid = ", ".join(sorted(can.interfaces.VALID_INTERFACES))
            raise DeviceError(
                self._name, f"interface={cfg.interface!r}", "unknown python-can interface",
                f"use one of: {valid}",
            )  # fmt: skip
        kwargs = {"channel": cfg.channel, "bitrate": cfg.bitrate, **cfg.bus_kwargs}
        try:
            if cfg.interface == "slcan":
                return BulkSlcanBus(**kwargs)
            return can.Bus(interface=cfg.interface, **kwargs)
        except can.CanInterfaceNotImplementedError as e:
            raise DeviceError(
                self._name, f"interface={cfg.interface!r}", f"not usable here: {_first_line(e)}",
                "install the adapter's driver or pick another interface",
            ) from None  # fmt: skip
        except Exception as e:  # backends raise anything, even NameError for a missing library
            raise _open_error(self._name, cfg, e) from None

    def _close_bus(self) -> None:
        self._bus_ok.clear()
        bus, self._bus = self._bus, None
        if bus is not None:
            with contextlib.suppress(can.CanError, OSError):  # unplugged: nothing to release
                bus.shutdown()
            port = getattr(bus, "serialPortOrig", None)  # slcan: shutdown fails before closing
            if port is not None:
                with contextlib.suppress(OSError):
                    port.close()

    def _reconnect(self, err: Exception) -> None:
        """Reopen the bus after a read failure, until it opens or `stop()` is called."""
        self._error(f"bus read failed: {_first_line(err)}", "read_errors")
        self._close_bus()
        self._note(state="reconnecting", message=f"bus lost ({_first_line(err)}); reopening")
        while not self._stop.wait(self.config.reconnect_s):
            try:
                self._bus = self._open_bus()
            except DeviceError as e:
                self._note(message=f"bus lost; reopening failed: {e.problem}")
                continue
            self._bus_ok.set()
            with self._lock:
                self._health.reconnects += 1
                self._health.state = "running"
                self._health.message = ""
            return

    def _sync_loop(self) -> None:
        """Send SYNC at the sample rate; every period gets a seq, whether its send worked."""
        self._register_thread()
        try:
            period = round(1e9 / self.config.rate_hz)
            seq, due = 0, monotonic_ns()
            while not self._stop.is_set():
                now = monotonic_ns()
                self._sent.append((seq, now))  # before the send, so no answer can precede it
                bus = self._bus
                if bus is not None and self._bus_ok.is_set():
                    try:
                        bus.send(sync_message(seq % SYNC_COUNTER_MAX + 1))
                    except (can.CanError, OSError, ValueError) as e:
                        self._error(f"SYNC send failed: {_first_line(e)}", "send_errors")
                seq += 1
                due += period
                now = monotonic_ns()
                # A short starvation (a busy host) is caught up with back-to-back SYNCs so
                # that the rate holds; a long one restarts the schedule rather than flooding
                # the bus, and is counted.
                if now - due > _SYNC_CATCH_UP * period:
                    self._count("sync_late")
                    due = now
                elif due > now:
                    self._stop.wait((due - now) / 1e9)
        finally:
            self._unregister_thread()

    def _read_loop(self, sink: SampleSink) -> None:
        """Receive frames, assemble samples, watch the nodes; never raises."""
        self._register_thread()
        cfg = self.config
        asm = Assembler(
            self.stream, cfg.nodes, cfg.calibration, cfg.rate_hz, cfg.pdo_timeout_s, cfg.send_sync
        )
        watch = NodeWatch(cfg.nodes, cfg.pdo_timeout_s, cfg.heartbeat_timeout_s, cfg.send_sync)
        try:
            self._read_frames(sink, asm, watch)
        finally:
            self._publish(asm, watch, monotonic_ns())
            self._unregister_thread()

    def _read_frames(self, sink: SampleSink, asm: Assembler, watch: NodeWatch) -> None:
        sent, own_sync = self._sent, self.config.send_sync
        next_check = 0
        while not self._stop.is_set():
            try:
                msg = self._bus.recv(0.005)  # type: ignore[union-attr]
            except (ValueError, IndexError) as e:  # a garbled line from a serial adapter
                self._error(f"garbled frame: {_first_line(e)}", "bad_frames")
                continue
            except (can.CanError, OSError, AttributeError) as e:
                self._reconnect(e)
                continue
            now = monotonic_ns()
            while sent:
                asm.on_sync(*sent.popleft())
            if msg is not None:
                aid = msg.arbitration_id
                if msg.is_error_frame:
                    name = bus_error_name(aid)
                    self._error(f"bus error frame: {name}", "error_frames")
                    self._count(f"error_frames {name}")
                elif TPDO1_BASE < aid <= TPDO1_BASE + 6 and not msg.is_remote_frame:
                    node = aid - TPDO1_BASE
                    watch.pdo(node, now)
                    if len(msg.data) == 8:
                        for s in asm.on_pdo(node, msg.data, now):
                            self._deliver(sink, s)
                    else:
                        self._count("bad_pdos")
                elif HEARTBEAT_BASE < aid <= HEARTBEAT_BASE + 6 and msg.data:
                    watch.heartbeat(aid - HEARTBEAT_BASE, decode_heartbeat(msg.data), now)
                elif aid == SYNC_ID and msg.data:
                    if own_sync:
                        self._count("foreign_syncs")  # a second SYNC master on the bus
                    else:
                        asm.on_foreign_sync(msg.data[0], now)
            if now >= next_check:  # timeouts and health, every 10 ms
                next_check = now + 10_000_000
                asm.expire(now)
                self._publish(asm, watch, now)

    def _deliver(self, sink: SampleSink, sample: Sample) -> None:
        try:
            sink(sample)
        except Exception as e:  # a failing sink must not stop the bus reader
            self._error(f"sink raised {type(e).__name__}: {_first_line(e)}", "sink_errors")

    def _count(self, key: str) -> None:
        with self._lock:
            self._stats[key] += 1

    def _error(self, text: str, key: str) -> None:
        with self._lock:
            self._stats[key] += 1
            self._last_error = text
            self._last_error_ns = monotonic_ns()

    def _publish(self, asm: Assembler, watch: NodeWatch, now: int) -> None:
        """Copy the assembler's and the watch's findings into health."""
        problems = watch.problems(now, asm.any_pdo_ns)
        with self._lock:
            extra: dict[str, int | float | str] = {**self._stats, **asm.stats}
            extra["silent_nodes"] = ",".join(str(n) for n in watch.silent)
            extra["next_seq"] = asm.final if asm.final is not None else 0
            if self._last_error:
                extra["last_error"] = self._last_error
            recent = now - self._last_error_ns < 2_000_000_000
            h = self._health
            h.received, h.dropped, h.last_seen_ns = (
                asm.delivered,
                asm.dropped,
                asm.last_delivered_ns,
            )
            h.extra = extra
            if h.state in ("running", "degraded"):
                h.state = "degraded" if problems else "running"
                h.message = "; ".join(problems) or (self._last_error if recent else "")


def _validate(cfg: ExoConfig, name: str) -> None:
    """Raise DeviceError for settings the driver cannot work with."""
    if not cfg.rate_hz > 0:
        raise DeviceError(name, f"rate_hz={cfg.rate_hz}", "must be positive", "use e.g. 500")
    nodes = tuple(cfg.nodes)
    if not nodes or len(set(nodes)) != len(nodes) or any(n not in NODES for n in nodes):
        raise DeviceError(name, f"nodes={nodes}", "not distinct nodes of 1..6", "use 1..6")
    for key in ("pdo_timeout_s", "heartbeat_timeout_s", "reconnect_s"):
        if getattr(cfg, key) is None and key == "heartbeat_timeout_s":
            continue
        if not getattr(cfg, key) > 0:
            raise DeviceError(name, f"{key}={getattr(cfg, key)}", "must be positive", "e.g. 0.05")


def _first_line(e: BaseException) -> str:
    text = str(e).strip() or type(e).__name__
    return text.splitlines()[0]


def _open_error(name: str, cfg: ExoConfig, e: BaseException) -> DeviceError:
    """A one-line DeviceError for a bus that would not open."""
    root: BaseException = e
    while root.__cause__ is not None or root.__context__ is not None:
        root = root.__cause__ or root.__context__  # type: ignore[assignment]
    errno = getattr(root, "errno", None)
    where, text = f"channel={cfg.channel!r}", _first_line(e)
    if errno == 13 or "ermission" in text:
        return DeviceError(name, where, "permission denied", "add your user to the dialout group")
    if errno in (2, 6, 19) or "No such" in text:
        return DeviceError(name, where, "no such channel", "check the cable and the channel name")
    if errno == 25 or "Inappropriate ioctl" in text:
        return DeviceError(name, where, "not a serial port", "give the adapter's tty")
    if errno == 97:
        return DeviceError(
            name, f"interface={cfg.interface!r}", "this kernel has no SocketCAN",
            "load the can and can_raw modules or use another interface",
        )  # fmt: skip
    if "librar" in text or isinstance(e, NameError | ImportError):
        return DeviceError(
            name, f"interface={cfg.interface!r}", f"driver library missing ({text})",
            "install the adapter vendor's library or pick another interface",
        )  # fmt: skip
    if isinstance(e, ValueError):
        return DeviceError(name, f"bitrate={cfg.bitrate}", text, "use a bitrate the adapter has")
    return DeviceError(name, where, f"cannot open the bus: {text}", "check the adapter")
