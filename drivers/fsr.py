"""The FSR fingertip ADC board over serial: `FsrDriver`.

The board streams samples from power-up; commands are sent but replies are never waited for
(older firmware ignores them). The wire format is in `uvta.drivers.fsr_codec`.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import serial

from uvta.drivers.base import (
    CounterUnwrapper,
    Device,
    DeviceError,
    FsrReading,
    Health,
    Sample,
    SampleSink,
)
from uvta.drivers.fsr_codec import (
    OP_SET_RATE,
    OP_START,
    FrameDecoder,
    Reply,
    SampleFrame,
    encode_command,
    seq_wraps,
)


@dataclass
class FsrConfig:
    """Where the FSR board is and how to run it."""

    port: str  # pyserial URL or device path: "/dev/ttyACM0", "loop://", a pty path
    baudrate: int = 2_000_000  # USB CDC ignores it; a real UART needs the board's value
    rate_hz: int = 1000  # sent as a set-rate command after start
    reconnect_interval_s: float = 0.2
    stream: str = "fsr"
    read_timeout_s: float = 0.1  # bounds how long a blocking read holds the reader thread
    # Pause after each read so bursts pile up: 0.002 s cuts CPU by about a quarter at 1 kHz
    # and delays arrival stamps by up to that much. 0 reads each USB burst as it lands.
    min_read_interval_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.port:
            raise DeviceError("fsr", "port", "no serial port given", "set port, e.g. /dev/ttyACM0")
        for name in ("baudrate", "rate_hz", "reconnect_interval_s", "read_timeout_s"):
            if not getattr(self, name) > 0:
                value = getattr(self, name)
                raise DeviceError("fsr", f"{name}={value}", "must be positive", "fix the value")
        if self.min_read_interval_s < 0:
            raise DeviceError("fsr", "min_read_interval_s", "must not be negative", "use 0 or more")


def _connect(config: FsrConfig) -> serial.SerialBase:
    return serial.serial_for_url(
        config.port, baudrate=config.baudrate, timeout=config.read_timeout_s, write_timeout=0.5
    )


def open_port(config: FsrConfig) -> serial.SerialBase:
    """Open the configured port; user mistakes become a one-line DeviceError."""
    try:
        return _connect(config)
    except ValueError as e:
        if "baud" in str(e).lower():
            fix = "use the board's baud rate (2000000 for the USB board)"
            raise DeviceError(config.stream, f"baudrate={config.baudrate}", str(e), fix) from None
        fix = "give a device path or pyserial URL"
        raise DeviceError(config.stream, f"port={config.port}", str(e), fix) from None
    except (serial.SerialException, OSError) as e:
        raise port_error(config, e) from None


def port_error(config: FsrConfig, e: OSError) -> DeviceError:
    """The DeviceError for a failed open, chosen by errno."""
    device, setting, port = config.stream, f"port={config.port}", config.port
    if e.errno in (errno.ENOENT, errno.ENODEV, errno.ENXIO):
        return DeviceError(
            device,
            setting,
            f"no such port {port}",
            "check the cable; list ports with `python -m serial.tools.list_ports`",
        )
    if e.errno in (errno.EACCES, errno.EPERM):
        return DeviceError(
            device,
            setting,
            f"permission denied on {port}",
            "add the user to the dialout group (then log in again) or add a udev rule",
        )
    if e.errno == errno.EBUSY:
        return DeviceError(device, setting, f"{port} is busy", "close the program using it")
    if "configure" in str(e):  # termios refused: not a serial port, or the baud rate
        return DeviceError(
            device,
            f"{setting}, baudrate={config.baudrate}",
            f"{port} refused the serial settings ({e})",
            "check that it is the board's serial port and its baud rate (2000000)",
        )
    return DeviceError(device, setting, f"cannot open {port}: {e}", "check the port setting")


class FsrDriver(Device):
    """Reads FSR frames from a serial port on its own thread and hands out samples."""

    def __init__(self, config: FsrConfig) -> None:
        super().__init__(config.stream)
        self.config = config
        self._ser: serial.SerialBase | None = None
        self._port_lock = threading.Lock()
        self._decoder = FrameDecoder()
        self._cmd_seq = 0
        self._seq = CounterUnwrapper(16)
        self._t_us = CounterUnwrapper(32)
        self._seq_base = 0  # added after counter wraps missed in a long gap or a restart
        self._t_base = 0
        self._last: tuple[int, int, int] | None = None  # (seq, t_us, arrival_ns) delivered
        self._anchor: tuple[int, int] | None = None  # (seq, t_us) where rate is measured from
        self._backwards = 0  # consecutive frames that went back in time
        self._lost_ns = 0
        self._replies = 0
        self._other = 0

    def _open(self, sink: SampleSink) -> list[tuple[str, Callable[[], None]]]:
        """Open the port, send start and set-rate; the reader loop delivers to `sink`."""
        self._ser = open_port(self.config)
        self._send_setup()
        self._note(state="running", message="")
        return [("fsr", lambda: self._run(sink))]

    def _wake(self) -> None:
        with self._port_lock:
            if self._ser is not None:
                with contextlib.suppress(Exception):  # only wakes a blocking pyserial read
                    self._ser.cancel_read()

    def _close(self) -> None:
        self._close_port()

    def send(self, op: int, arg: int = 0) -> bool:
        """Send one command to the board (no reply is awaited); False if it could not go."""
        with self._port_lock:
            ser = self._ser
            if ser is None:
                return False
            self._cmd_seq = (self._cmd_seq + 1) & 0xFFFF
            try:
                ser.write(encode_command(self._cmd_seq, op, arg))
            except (serial.SerialException, OSError, TypeError) as e:
                self._note(message=f"command {op} not sent: {e}")
                return False
        return True

    def _send_setup(self) -> None:
        self.send(OP_START)
        self.send(OP_SET_RATE, int(self.config.rate_hz))

    def _close_port(self) -> None:
        with self._port_lock:
            ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(Exception):  # the device may already be gone
                ser.close()

    def _run(self, sink: SampleSink) -> None:
        while not self._stop_event.is_set():
            ser = self._ser
            if ser is None:
                self._reopen()
                continue
            try:
                data = self._read(ser)
            except (serial.SerialException, OSError, TypeError, AttributeError) as e:
                if not self._stop_event.is_set():
                    self._lost(e)
                continue
            if data:
                self._consume(data, time.monotonic_ns(), sink)
                if self.config.min_read_interval_s > 0:
                    self._stop_event.wait(self.config.min_read_interval_s)

    def _read(self, ser: serial.SerialBase) -> bytes:
        """What the port holds now, waiting up to the read timeout for the first byte."""
        if type(ser) is serial.Serial:  # an OS port: select + os.read costs a third of pyserial
            fd = ser.fd
            if not select.select([fd], [], [], self.config.read_timeout_s)[0]:
                return b""
            try:
                data = os.read(fd, 65536)
            except BlockingIOError:
                return b""
            if not data:  # readable but empty: the device is gone
                raise serial.SerialException("device disconnected")
            return data
        n = ser.in_waiting  # URL ports (loop://, socket://...): pyserial's own calls
        if n:
            return ser.read(n)
        data = ser.read(1)
        n = ser.in_waiting if data else 0
        return data + ser.read(n) if n else data

    def _lost(self, err: Exception) -> None:
        self._close_port()
        self._decoder.flush()
        self._lost_ns = time.monotonic_ns()
        every = self.config.reconnect_interval_s
        msg = f"port {self.config.port} lost ({err}); retrying every {every} s"
        self._note(state="reconnecting", message=msg)

    def _reopen(self) -> None:
        try:
            ser = _connect(self.config)
        except (serial.SerialException, OSError, ValueError):
            self._stop_event.wait(self.config.reconnect_interval_s)
            return
        with self._port_lock:
            self._ser = ser
        self._send_setup()
        gap_s = (time.monotonic_ns() - self._lost_ns) / 1e9
        with self._lock:
            h = self._health
            h.reconnects += 1
            h.state, h.message = "running", ""
            h.extra["last_gap_s"] = gap_s
            h.extra["disconnected_s_total"] = h.extra.get("disconnected_s_total", 0.0) + gap_s

    def _consume(self, data: bytes, arrival_ns: int, sink: SampleSink) -> None:
        received = dropped = replies = other = 0
        for f in self._decoder.feed(data):
            if type(f) is SampleFrame and not f.status:
                gap = self._deliver(f, arrival_ns, sink)
                if gap >= 0:
                    received += 1
                    dropped += gap
            elif type(f) is Reply:
                replies += 1
            else:
                other += 1
        with self._lock:
            h = self._health
            if received:
                h.received += received
                h.dropped += dropped
                h.last_seen_ns = arrival_ns
            if replies or other:
                self._replies += replies
                self._other += other

    def health(self) -> Health:
        """A snapshot of the health counters, with the decoder's counts."""
        h = super().health()
        d = self._decoder
        h.crc_errors = d.crc_errors
        h.extra.update(
            bytes_read=d.bytes_fed,
            frames_decoded=d.frames,
            garbage_bytes=d.garbage_bytes,
            malformed=d.malformed,
            oversize=d.oversize,
            replies=self._replies,
            other_frames=self._other,  # status frames, stray commands
        )
        return h

    def _deliver(self, f: SampleFrame, arrival_ns: int, sink: SampleSink) -> int:
        """Unwrap and hand out one sample; returns the seq gap before it, -1 if not delivered."""
        seq = self._seq.update(f.seq) + self._seq_base
        t_us = self._t_us.update(f.t_dev_us) + self._t_base
        last = self._last
        if last is not None:
            if seq <= last[0] or t_us < last[1]:  # a duplicate, or the board restarted
                self._backwards += 1
                if self._backwards < 3:
                    return -1
                self._rebase(f, arrival_ns)
                seq = self._seq.update(f.seq) + self._seq_base
                t_us = self._t_us.update(f.t_dev_us) + self._t_base
            elif t_us - last[1] > 10_000_000 and self._anchor is not None:
                # long gap: seq may have wrapped unseen; the device clock says how often
                a_seq, a_t = self._anchor
                rate = (last[0] - a_seq) * 1e6 / max(last[1] - a_t, 1)
                k = seq_wraps(seq - last[0], t_us - last[1], rate)
                self._seq_base += k << 16
                seq += k << 16
        self._backwards = 0
        if self._anchor is None:
            self._anchor = (seq, t_us)
        gap = 0 if last is None else seq - last[0] - 1
        self._last = (seq, t_us, arrival_ns)
        try:
            sink(Sample(self.stream, seq, t_us * 1000, arrival_ns, FsrReading(f.counts)))
        except Exception as e:  # a failing consumer must not stop the reader
            self._note(message=f"sink raised {type(e).__name__}: {e}")
        return gap

    def _rebase(self, f: SampleFrame, arrival_ns: int) -> None:
        """The board restarted: continue seq and device time from where they were."""
        last_seq, last_t, last_arrival = self._last  # type: ignore[misc]
        self._seq.reset()
        self._t_us.reset()
        self._seq_base = last_seq + 1 - f.seq
        self._t_base = last_t + max(1, (arrival_ns - last_arrival) // 1000) - f.t_dev_us
        self._anchor = None
        self._last = (last_seq, last_t, arrival_ns)
        with self._lock:
            self._health.extra["device_restarts"] = self._health.extra.get("device_restarts", 0) + 1
