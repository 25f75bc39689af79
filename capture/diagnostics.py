"""The `/diagnostics` message: every device's health, rates and clock state, and the fault
windows that changed, about once a second while an episode records."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from uvta.archive.schema import DeviceHealth, Diagnostics, KeyValue, set_time
from uvta.capture.faults import FaultWindow
from uvta.drivers.base import Device, Health


class EpisodeDiagnostics:
    """Builds one episode's `/diagnostics` messages.

    Rates and CPU shares are over the time since the previous message, measured, not assumed
    to be the nominal interval; the first message of an episode counts from its start, so an
    idle gap before it (or a previous episode) never enters its rates.
    """

    def __init__(
        self,
        devices: list[Device],
        clock_state: Callable[[str], Any],
        health: dict[str, Health],
        now_mono: int,
    ) -> None:
        self.devices = devices
        self._clock_state = clock_state  # stream -> the estimator's state (or None)
        self._prev = dict(health)
        self._prev_ns = now_mono

    def message(
        self, now_mono: int, epoch_offset_ns: int, faults: list[FaultWindow]
    ) -> Diagnostics:
        """The message as of `now_mono` (host monotonic ns), with the `faults` that changed."""
        msg = Diagnostics()
        set_time(msg.timestamp, now_mono + epoch_offset_ns)
        dt_s = (now_mono - self._prev_ns) / 1e9
        current: dict[str, Health] = {}
        for d in self.devices:
            h = d.health()
            current[d.stream] = h
            before = self._prev.get(d.stream)
            rate = cpu = 0.0
            if before is not None and dt_s > 0:
                rate = (h.received - before.received) / dt_s
                cpu = (h.cpu_s - before.cpu_s) / dt_s
            dh = DeviceHealth(
                name=d.stream,
                state=h.state,
                message=h.message,
                received=h.received,
                dropped=h.dropped,
                crc_errors=h.crc_errors,
                reconnects=h.reconnects,
                rate_hz=float(rate),
                cpu_fraction=float(cpu),
            )
            cs = self._clock_state(d.stream)
            if cs is not None:
                dh.clock_offset_ns, dh.clock_skew_ppm = cs.offset_ns, cs.skew_ppm
                dh.clock_resets = cs.resets
            for k, v in sorted(h.extra.items()):
                dh.extra.append(KeyValue(key=str(k), value=str(v)))
            msg.devices.append(dh)
        for w in faults:
            msg.faults.append(w.to_message())
        self._prev, self._prev_ns = current, now_mono
        return msg
