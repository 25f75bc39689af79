"""The capture-time estimator against a simulated device whose true capture times are known."""

import numpy as np
import pytest

from uvta.capture.clock import CaptureClock, ClockConfig, supporting_line


def simulate(
    seconds: float,
    rate_hz: float,
    skew_ppm: float,
    jitter_mean_us: float,
    floor_us: float = 300.0,
    seed: int = 0,
    dev_offset_us: int = 123_456_789,
    host0_ns: int = 5_000_000_000_000,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True capture time, device time and arrival time (ns) for a device with skew + delay."""
    rng = np.random.default_rng(seed)
    n = int(seconds * rate_hz)
    true = host0_ns + (np.arange(n) * (1e9 / rate_hz)).astype(np.int64)
    dev = dev_offset_us * 1000 + ((true - host0_ns) * (1 + skew_ppm * 1e-6)).astype(np.int64)
    delay = floor_us * 1e3 + rng.exponential(jitter_mean_us * 1e3, n)
    arrival = np.maximum.accumulate(true + delay.astype(np.int64))  # delivery keeps order
    return true, dev, arrival


def simulate_usb_frames(
    seconds: float, skew_ppm: float, frame_us: float = 1000.0, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 1 kHz board sampling on its own clock, delivered on the host's 1 ms USB frames.

    Sample k is taken at device time k ms; it leaves with the first frame after it, plus a
    floor latency and exponential jitter per frame. The two clocks beat: the envelope of
    arrival - device time is a staircase that slips one frame every 1 / skew seconds.
    """
    rng = np.random.default_rng(seed)
    k = np.arange(int(seconds * 1000))
    dev = 987_654_321_000 + k * 1_000_000
    true = 5_000_000_000_000 + 333_333 + (k * 1e6 / (1 + skew_ppm * 1e-6)).astype(np.int64)
    frame = int(frame_us * 1000)
    poll = -(-true // frame) * frame
    polls, which = np.unique(poll, return_inverse=True)
    jitter = rng.exponential(200_000, len(polls)).astype(np.int64)[which]
    return true, dev, np.maximum.accumulate(poll + 240_000 + jitter)


def run(clock: CaptureClock, dev: np.ndarray, arrival: np.ndarray) -> np.ndarray:
    return np.array([clock.update(int(d), int(a)) for d, a in zip(dev, arrival, strict=True)])


@pytest.mark.parametrize("skew_ppm", [-100.0, 0.0, 100.0, 250.0])
def test_estimate_tracks_true_capture_time_with_skew(skew_ppm: float) -> None:
    true, dev, arr = simulate(60, 1000, skew_ppm, jitter_mean_us=1500)
    clock = CaptureClock(ClockConfig(latency_ns=300_000))  # the device's floor latency
    est = run(clock, dev, arr)
    err_us = np.abs(est - true)[10_000:] / 1e3  # after 10 s of learning
    naive_us = np.abs(arr - true)[10_000:] / 1e3
    assert np.percentile(err_us, 99) < 100, np.percentile(err_us, 99)
    assert np.percentile(err_us, 99) < np.percentile(naive_us, 99) / 20
    assert abs(clock.state().skew_ppm - skew_ppm) < 5


def test_a_lower_sample_drops_the_offset_at_once() -> None:
    clock = CaptureClock()
    for i in range(100):
        clock.update(i * 1_000_000, 10_000_000_000 + i * 1_000_000 + 2_000_000)
    # one sample with 1.5 ms less delay: the estimate must follow it immediately
    est = clock.update(100 * 1_000_000, 10_000_000_000 + 100 * 1_000_000 + 500_000)
    assert est == 10_000_000_000 + 100 * 1_000_000 + 500_000
    assert clock.state().drops >= 1


def test_estimate_is_causal_and_monotonic_for_regular_device_times() -> None:
    _, dev, arr = simulate(20, 500, 80.0, jitter_mean_us=3000, seed=3)
    est = run(CaptureClock(), dev, arr)
    assert (np.diff(est) > 0).all()
    assert (est <= arr).all()  # never after the sample arrived (latency 0)


def test_device_clock_reset_restarts_the_fit() -> None:
    true, dev, arr = simulate(20, 500, 100.0, jitter_mean_us=1000, seed=1)
    dev2 = dev.copy()
    dev2[5000:] = dev[5000:] - dev[5000] + 42  # the board rebooted: its clock restarted
    clock = CaptureClock(ClockConfig(latency_ns=300_000))
    est = run(clock, dev2, arr)
    assert clock.resets == 1
    err_us = np.abs(est - true) / 1e3
    assert np.percentile(err_us[7500:], 99) < 200  # re-learned after the reset


def test_gap_in_delivery_keeps_the_fit() -> None:
    """An unplug: nothing arrives for 2 s, then the device (still counting) comes back."""
    true, dev, arr = simulate(30, 1000, 100.0, jitter_mean_us=1000, seed=2)
    keep = np.ones(len(true), bool)
    keep[12_000:14_000] = False
    clock = CaptureClock(ClockConfig(latency_ns=300_000))
    est = run(clock, dev[keep], arr[keep])
    assert clock.resets == 0
    err_us = np.abs(est - true[keep]) / 1e3
    assert np.percentile(err_us[12_000:], 99) < 100


def test_clock_under_heavy_load_degrades_gracefully() -> None:
    """Bursts of 50-100 ms scheduling delay (a loaded host) must not drag the estimate."""
    true, dev, arr = simulate(40, 1000, 50.0, jitter_mean_us=1000, seed=4)
    rng = np.random.default_rng(9)
    for start in rng.integers(5000, 38_000, 20):
        arr[start : start + 80] += rng.integers(50, 100) * 1_000_000
    arr = np.maximum.accumulate(arr)
    est = run(CaptureClock(ClockConfig(latency_ns=300_000)), dev, arr)
    err_ms = np.abs(est - true)[5000:] / 1e6
    assert np.percentile(err_ms, 99) < 0.5


def test_seconds_late_samples_neither_reset_nor_drag_the_fit() -> None:
    """A starved host: a burst of samples arrives 1-4 s late; the fit must not move."""
    true, dev, arr = simulate(30, 500, 100.0, jitter_mean_us=1000, seed=5)
    arr[6000:6400] += 4_000_000_000 - np.arange(400) * 2_000_000  # catching up over 0.8 s
    arr = np.maximum.accumulate(arr)
    clock = CaptureClock(ClockConfig(latency_ns=300_000))
    est = run(clock, dev, arr)
    assert clock.resets == 0
    err_us = np.abs(est - true)[2500:] / 1e3
    assert np.percentile(err_us, 99) < 100


def test_a_clock_that_steps_back_while_counting_on_is_relearned() -> None:
    """A board rebooted for 3 s and carried its counter on from where it was."""
    true, dev, arr = simulate(30, 500, 100.0, jitter_mean_us=1000, seed=6)
    keep = np.ones(len(true), bool)
    keep[5000:6500] = False  # nothing arrives while it reboots
    dev2 = dev.copy()
    dev2[6500:] -= dev[6500] - dev[4999] - 2_000_000  # its device time resumes +2 ms later
    clock = CaptureClock(ClockConfig(latency_ns=300_000))
    est = run(clock, dev2[keep], arr[keep])
    assert clock.resets == 1
    err_us = np.abs(est - true[keep])[5000 + 3000 :] / 1e3  # 2 s to notice, 4 s to relearn
    assert np.percentile(err_us, 99) < 200


@pytest.mark.parametrize("skew_ppm", [100.0, -60.0])
def test_usb_frame_staircase_is_followed_through_its_corners(skew_ppm: float) -> None:
    """The beat of device sampling against host USB frames: a least-squares line through the
    staircase's bin minima tilts with where the window cuts the steps (errors of a few hundred
    us); the supporting line through the corners keeps the true skew."""
    true, dev, arr = simulate_usb_frames(150, skew_ppm)
    clock = CaptureClock(ClockConfig(latency_ns=240_000))
    est = run(clock, dev, arr)
    err_us = np.abs(est - true)[125_000:] / 1e3  # once the window holds several slips
    assert np.percentile(err_us, 99) < 30, np.percentile(err_us, 99)
    assert abs(clock.state().skew_ppm - skew_ppm) < 0.5


def test_supporting_line_lies_under_every_point_and_touches_the_hull() -> None:
    rng = np.random.default_rng(7)
    x = np.sort(rng.uniform(0, 100, 60))
    y = 3.0 - 0.2 * x + rng.exponential(1.0, 60)
    slope, intercept = supporting_line(list(zip(x.tolist(), y.tolist(), strict=True)))
    residual = y - (intercept + slope * x)
    assert residual.min() > -1e-9
    assert (residual < 1e-9).sum() >= 2  # an edge of the hull: two points on the line
    assert abs(slope + 0.2) < 0.05
