"""The recorder's fault rules on their own: a gap, a device that is unwell, corrupt frames and
a stream silent at the end, each told to one `FaultWatch` at known times."""

from __future__ import annotations

from uvta.capture.fault_watch import FaultWatch
from uvta.drivers.base import Device

MS = 1_000_000
T0 = 1_800_000_000_000_000_000  # epoch ns of the episode start


class Board(Device):
    """A device whose health the test sets, as a driver's loops would."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._note(state="running")

    def _open(self, sink):  # never started: the test tells the watch of samples itself
        return []

    def set(self, **health) -> None:
        self._note(**health)


def _begin(watch: FaultWatch, *devices: Device) -> None:
    watch.begin(T0, {d.stream: d.health() for d in devices})


def test_a_gap_is_one_window_of_the_samples_missing() -> None:
    fsr = Board("fsr")
    watch = FaultWatch([fsr])
    _begin(watch, fsr)
    for seq in range(10):
        watch.sample("fsr", seq, T0 + seq * MS, seq * MS, written=seq > 0)
    watch.sample("fsr", 60, T0 + 60 * MS, 60 * MS, written=True)  # 50 never came
    [w] = watch.faults.windows  # type: ignore[union-attr]
    assert (w.stream, w.kind, w.lost, w.start_ns, w.end_ns) == (
        "fsr", "samples", 50, T0 + 9 * MS, T0 + 60 * MS,
    )  # fmt: skip


def test_before_and_after_an_episode_a_gap_is_nobodys() -> None:
    fsr = Board("fsr")
    watch = FaultWatch([fsr])
    watch.sample("fsr", 0, T0 - 100 * MS, 0, written=False)
    watch.sample("fsr", 50, T0 - 50 * MS, 0, written=False)  # no episode open
    book = watch.begin(T0, {"fsr": fsr.health()})
    watch.end()
    watch.sample("fsr", 100, T0 + 50 * MS, 0, written=False)  # the episode has ended
    assert watch.faults is None and book.windows == []


def test_an_unwell_device_and_its_corrupt_frames_go_to_its_windows() -> None:
    exo, fsr = Board("exo"), Board("fsr")
    watch = FaultWatch([exo, fsr])
    _begin(watch, exo, fsr)
    watch.sample("fsr", 0, T0 + MS, MS, written=False)
    watch.sample("fsr", 11, T0 + 12 * MS, 12 * MS, written=True)  # 10 lost
    fsr.set(crc_errors=3)
    exo.set(state="degraded", message="node 3 silent")
    watch.poll(T0 + 20 * MS)
    faults = watch.faults  # type: ignore[union-attr]
    samples = faults.get("samples", "fsr")
    device = faults.get("device", "exo")
    assert samples is not None and samples.corrupt == 3
    assert device is not None and (device.state, device.message) == ("degraded", "node 3 silent")
    exo.set(state="running", message="")
    watch.poll(T0 + 900 * MS)
    assert faults.get("device", "exo") is None and not device.open  # closed when well again
    assert device.end_ns == T0 + 900 * MS


def test_a_stream_silent_at_the_end_is_a_window_to_the_end() -> None:
    cam, fsr = Board("camera/wrist"), Board("fsr")
    watch = FaultWatch([cam, fsr])
    _begin(watch, cam, fsr)
    offset = T0  # epoch = monotonic + offset, with monotonic 0 at the episode start
    watch.sample("camera/wrist", 0, T0 + 10 * MS, 10 * MS, written=False)
    for seq in range(1000):
        watch.sample("fsr", seq, T0 + seq * MS, seq * MS, written=seq > 0)
    watch.silent_at_end(999 * MS, offset)
    [w] = watch.faults.windows  # type: ignore[union-attr]
    assert (w.stream, w.lost, w.start_ns, w.end_ns) == (
        "camera/wrist",
        0,
        T0 + 10 * MS,
        T0 + 999 * MS,
    )
