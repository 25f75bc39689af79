"""The shared device interface: counters, CPU accounting and user-facing errors."""

import threading
import time

import pytest

from uvta.drivers.base import CounterUnwrapper, Device, DeviceError, Sample, thread_cpu_seconds


def test_unwrapper_counts_through_u16_wrap() -> None:
    u = CounterUnwrapper(16)
    raw = [65530 + i for i in range(6)] + list(range(10))
    out = [u.update(r % 65536) for r in raw]
    assert out == list(range(65530, 65546))


def test_unwrapper_u32_wrap_with_a_gap() -> None:
    u = CounterUnwrapper(32)
    assert u.update(2**32 - 1000) == 2**32 - 1000
    assert u.update(500) == 2**32 + 500  # jumped 1500 across the wrap


def test_unwrapper_does_not_advance_on_a_duplicate_or_reorder() -> None:
    u = CounterUnwrapper(16)
    u.update(10)
    u.update(11)
    assert u.update(11) == 11  # duplicate
    assert u.update(9) == 9  # reordered: reported behind, state unchanged
    assert u.update(12) == 12
    assert u.value == 12


def test_device_error_is_one_line_naming_device_setting_and_fix() -> None:
    err = DeviceError("fsr /dev/ttyACM7", "port", "no such port", "check the cable")
    text = str(err)
    assert "\n" not in text
    assert text.startswith("fsr /dev/ttyACM7: no such port (port)")
    assert text.endswith("check the cable")


class _Spinner(Device):
    """A device whose one thread burns CPU, to check the accounting."""

    def __init__(self) -> None:
        super().__init__("spin")
        self.closed = 0

    def _open(self, sink):
        def run() -> None:
            n = 0
            while not self._stop_event.is_set():
                n += 1
                if n % 1000 == 0:
                    sink(Sample(self.stream, n, None, time.monotonic_ns(), n))

        return [("spin", run)]

    def _close(self) -> None:
        self.closed += 1


def test_cpu_time_of_driver_threads_is_counted_and_kept_after_exit() -> None:
    got: list[Sample] = []
    dev = _Spinner()
    dev.start(got.append)
    time.sleep(0.3)
    running = dev.health().cpu_s
    dev.stop()
    after = dev.health().cpu_s
    assert got, "the spinner delivered nothing"
    assert running > 0.05  # it spun for 0.3 s; even on a contended core some ticks land
    assert after >= running  # time of an exited thread is kept
    assert dev.closed == 1 and dev.health().state == "stopped"


def test_lifecycle_refuses_a_second_start_and_stops_twice_safely() -> None:
    dev = _Spinner()
    dev.start(lambda s: None)
    with pytest.raises(RuntimeError, match="already started"):
        dev.start(lambda s: None)
    dev.stop()
    dev.stop()
    assert not any(t.name == "spin" and t.is_alive() for t in threading.enumerate())
    dev.start(lambda s: None)  # a stopped device starts again
    dev.stop()


def test_thread_cpu_of_a_vanished_thread_is_zero() -> None:
    assert thread_cpu_seconds([2**31 - 1]) == 0.0


@pytest.mark.parametrize("bits", [8, 16, 32])
def test_unwrapper_long_run(bits: int) -> None:
    u = CounterUnwrapper(bits)
    mod = 1 << bits
    step = max(1, mod // 7)
    for i in range(50):
        assert u.update((i * step) % mod) == i * step
