"""The recorder's fault rules and their state: from samples and device health to fault windows.

The writer thread tells one `FaultWatch` of every sample and polls it for device health; it
keeps each stream's continuity (`StreamWatch`), the device each stream comes from, the last
problem each device reported, and writes what it finds into the open episode's `Faults`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from uvta.capture.faults import MERGE_NS, Faults, StreamWatch
from uvta.drivers.base import Device, Health

PROBLEM_RECENT_NS = 2_000_000_000  # a device message this recent explains a new loss


@dataclass
class _Episode:
    faults: Faults
    start_ns: int  # epoch ns
    crc: dict[str, int] = field(default_factory=dict)  # device CRC errors at the last poll


class FaultWatch:
    """Gap, silence, device-state and corrupt-frame rules over one recorder's devices."""

    def __init__(self, devices: list[Device]) -> None:
        self._names = {d.stream for d in devices}
        self._devices = devices
        self._watch: dict[str, StreamWatch] = {}
        self._device_of: dict[str, str] = {}  # sample stream -> device stream
        self._problem: dict[str, tuple[int, str]] = {}  # device -> (epoch ns, last message)
        # the open episode, swapped whole: the writer thread reads it while another begins
        self._episode: _Episode | None = None

    def begin(self, start_ns: int, health: dict[str, Health]) -> Faults:
        """A new episode starting at `start_ns` (epoch ns): its empty fault book."""
        crc = {name: h.crc_errors for name, h in health.items()}
        self._episode = _Episode(Faults(), start_ns, crc)
        return self._episode.faults

    @property
    def faults(self) -> Faults | None:
        """The open episode's fault book (None between episodes)."""
        ep = self._episode
        return ep.faults if ep is not None else None

    def end(self) -> None:
        """The episode is closed: later samples only keep the stream state current."""
        self._episode = None

    def sample(self, stream: str, seq: int, capture: int, arrival: int, written: bool) -> None:
        """One sample (capture time epoch ns, host arrival monotonic ns); `written` says
        whether its stream already has samples in the open episode."""
        watch = self._watch.get(stream)
        if watch is None:
            watch = self._watch[stream] = StreamWatch()
        loss = watch.update(seq, capture)
        watch.arrival = arrival
        # A gap counts when it reaches into the episode: it ends after its start (the part
        # before is not the episode's), or after a sample already written into it (one the
        # writer's queue held from before the start).
        ep = self._episode
        if ep is None or loss is None or not (capture >= ep.start_ns or written):
            return
        lost, before = loss
        if before < ep.start_ns < capture and not written:
            # a gap across the start: only its part inside the episode counts, shared by time
            lost = max(1, round(lost * (capture - ep.start_ns) / (capture - before)))
            before = ep.start_ns
        ep.faults.samples(stream, lost, before, capture, self._recent(stream, capture))

    def poll(self, now: int) -> None:
        """Device states and corrupt-frame counts into fault windows; close quiet ones."""
        ep = self._episode
        if ep is None:
            return
        faults = ep.faults
        for d in self._devices:
            h = d.health()
            if h.message:
                self._problem[d.stream] = (now, h.message)
            if h.state != "running" or h.message:
                faults.device(d.stream, h.state, h.message, now)
            elif (w := faults.get("device", d.stream)) is not None:
                faults.close(w, now)
            corrupt = h.crc_errors - ep.crc.get(d.stream, h.crc_errors)
            ep.crc[d.stream] = h.crc_errors
            if corrupt > 0:
                for w in faults.open_windows():
                    if w.kind == "samples" and self._device(w.stream) == d.stream:
                        w.corrupt, w.dirty = w.corrupt + corrupt, True
                        break
        for w in faults.open_windows():
            if w.kind == "samples":
                watch = self._watch.get(w.stream)
                if watch is not None and watch.capture - w.end_ns > MERGE_NS:
                    faults.close(w, w.end_ns)

    def silent_at_end(self, newest_arrival: int, epoch_offset_ns: int) -> None:
        """A stream silent when the episode ends is a window to its end: no later sample in
        the file will show the gap. Only at the end: while recording, a pause in arrivals can
        be a late burst whose capture times fill it (a tracker child delivering 0.5 s at
        once), which the gap watch then rightly ignores. Measured in host arrival time against
        the newest arrival handled (monotonic ns), so a writer that is behind flags nothing
        and no device clock estimate can make another stream look silent."""
        ep = self._episode
        if ep is None:
            return
        newest = newest_arrival + epoch_offset_ns
        for stream, watch in self._watch.items():
            if newest_arrival - watch.arrival <= watch.silence_ns:
                continue
            start = max(watch.capture, ep.start_ns)
            if newest > start:  # a window, or one still open from a gap just before widened
                ep.faults.samples(stream, 0, start, newest, self._recent(stream, newest))

    def _recent(self, stream: str, at: int) -> str:
        """The device's last problem message if it is recent enough to explain a loss."""
        t, message = self._problem.get(self._device(stream), (0, ""))
        return message if at - t < PROBLEM_RECENT_NS else ""

    def _device(self, stream: str) -> str:
        """The device a sample stream comes from ("tracker/wrist" -> "tracker")."""
        device = self._device_of.get(stream)
        if device is None:
            device = stream if stream in self._names else stream.rsplit("/", 1)[0]
            self._device_of[stream] = device
        return device
