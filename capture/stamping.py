"""Each sample's estimated capture time on the host's monotonic clock.

How a stream is stamped depends on its device's clock (`Device.device_clock`): a device
clock is mapped onto the host by a running estimator per stream (uvta.capture.clock), a
host-clock device's own stamp is trusted, and a device with no clock is stamped at arrival;
each minus the stream's known latency. A sub-stream ("fsr/raw") takes its device's kind and
latency.
"""

from __future__ import annotations

from typing import Any

from uvta.capture.clock import CaptureClock, ClockConfig
from uvta.drivers.base import Sample


class CaptureStamper:
    """Per-stream capture-time estimators; stateful (one per recording session)."""

    def __init__(self, clock_kinds: dict[str, str], latency_ns: dict[str, int]) -> None:
        self._kind = dict(clock_kinds)  # stream -> "device" | "host" | "none"
        self._latency = dict(latency_ns)
        self._clocks: dict[str, CaptureClock] = {}

    def capture_time_ns(self, sample: Sample) -> int:
        """Estimated capture time (host monotonic ns) of one sample."""
        base = sample.stream.split("/")[0] if sample.stream not in self._kind else None
        kind = self._kind.get(sample.stream) or self._kind.get(base or "", "device")
        latency = self._latency.get(sample.stream, self._latency.get(base or "", 0))
        if sample.device_time_ns is None or kind == "none":
            return sample.host_arrival_ns - latency
        if kind == "host":
            return sample.device_time_ns - latency
        clock = self._clocks.get(sample.stream)
        if clock is None:
            clock = self._clocks[sample.stream] = CaptureClock(ClockConfig(latency_ns=latency))
        return clock.update(sample.device_time_ns, sample.host_arrival_ns)

    def state(self, stream: str) -> Any:
        """The estimator's state for a stream (None before its first sample)."""
        c = self._clocks.get(stream)
        return c.state() if c else None

    def metadata(self) -> dict[str, str]:
        """Per-device clock kind and latency, as the episode file records them."""
        out = {f"device_clock.{s}": kind for s, kind in sorted(self._kind.items())}
        out |= {f"latency_ns.{s}": str(ns) for s, ns in sorted(self._latency.items())}
        return out


__all__ = ["CaptureStamper"]
