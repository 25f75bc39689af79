"""Exoskeleton encoders over CAN: `ExoDriver` on any python-can bus.

The codec lives in `uvta.drivers.exo_codec`, the grouping of TPDOs into samples and the per-node
silence watch in `uvta.drivers.exo_assembly`.

Sample times: with `send_sync` the driver stamps `device_time_ns` with the host clock at the
moment it hands the SYNC to the bus (the encoders have no clock of their own; this is when
they latched, up to the bus latency); when an adapter generates SYNC it is None.
"""

from __future__ import annotations

import collections
import contextlib
import re
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can
from can.interfaces.slcan import slcanBus

from uvta.drivers.base import Device, DeviceError, Sample, SampleSink, monotonic_ns
from uvta.drivers.exo_assembly import Assembler, NodeWatch, bus_error_name
from uvta.drivers.exo_codec import (
    HEARTBEAT_BASE,
    NODES,
    SYNC_COUNTER_MAX,
    SYNC_ID,
    TPDO1_BASE,
    ExoCalibration,
    decode_heartbeat,
    sync_message,
)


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
    pdo_timeout_s: float = 0.05  # a node this far behind the others has lost the period
    stall_s: float = 1.0  # the whole bus quiet this long: the pending periods are lost
    calibration: ExoCalibration = field(default_factory=ExoCalibration)
    # Where `calibration` came from, as episodes name it; "none" reads raw encoder angles.
    calibration_source: str = "none"
    stream: str = "exo"
    # Passed to the python-can bus, e.g. slcan: {"tty_baudrate": 115200, "sleep_after_open": 0.1}
    # (python-can waits 2 s after opening a serial adapter unless told otherwise).
    bus_kwargs: dict[str, Any] = field(default_factory=dict)
    reconnect_s: float = 0.5  # pause between attempts to reopen a failed bus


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
        # Samples carry the host time their SYNC went out (when the encoders latched), or
        # nothing when an adapter makes the SYNC.
        self.device_clock = "host" if cfg.send_sync else "none"
        _validate(cfg, self._name)
        self._bus: can.BusABC | None = None
        self._bus_ok = threading.Event()
        self._sent: collections.deque[tuple[int, int]] = collections.deque()
        self._stats: collections.Counter[str] = collections.Counter()
        self._last_error = ""
        self._last_error_ns = 0

    def use_calibration(self, calibration: ExoCalibration, source: str) -> None:
        """Read angles through `calibration` (named `source` in episodes) from the next start."""
        if self._loops.started:
            raise RuntimeError("ExoDriver: set the calibration before start()")
        self.config.calibration = calibration
        self.config.calibration_source = source

    def _open(self, sink: SampleSink) -> list[tuple[str, Callable[[], None]]]:
        """Open the bus; one `ExoReading` sample per answered SYNC period goes to `sink`."""
        self._bus = self._open_bus()
        self._bus_ok.set()
        self._sent.clear()
        self._note(state="running", message="")
        loops = [("exo-read", lambda: self._read_loop(sink))]
        if self.config.send_sync:
            loops.append(("exo-sync", self._sync_loop))
        return loops

    def _close(self) -> None:
        self._close_bus()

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
        while not self._stop_event.wait(self.config.reconnect_s):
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
        period = round(1e9 / self.config.rate_hz)
        seq, due = 0, monotonic_ns()
        while not self._stop_event.is_set():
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
                self._stop_event.wait((due - now) / 1e9)

    def _read_loop(self, sink: SampleSink) -> None:
        """Receive frames, assemble samples, watch the nodes; never raises."""
        cfg = self.config
        asm = Assembler(
            self.stream,
            cfg.nodes,
            cfg.calibration,
            cfg.rate_hz,
            cfg.pdo_timeout_s,
            cfg.send_sync,
            stall_s=cfg.stall_s,
        )
        watch = NodeWatch(cfg.nodes, cfg.pdo_timeout_s, cfg.heartbeat_timeout_s, cfg.send_sync)
        try:
            self._read_frames(sink, asm, watch)
        finally:
            self._publish(asm, watch, monotonic_ns())

    def _read_frames(self, sink: SampleSink, asm: Assembler, watch: NodeWatch) -> None:
        sent, own_sync = self._sent, self.config.send_sync
        next_check = 0
        while not self._stop_event.is_set():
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
                asm.expire(now, idle=msg is None)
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
