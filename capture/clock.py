"""Per-stream capture-time estimation on the one host clock (docs/conventions.md, "Time").

Arrival time is not capture time: USB and CAN delivery add a delay that is never negative and
often large (batching, scheduling). The device's own counter is regular but runs on its own
oscillator. So, per stream, fit host = t_dev + a + s * t_dev from the *lower envelope* of
d = arrival - t_dev (the samples that were delayed least), then subtract the constant
transport latency measured for the device. The envelope is tracked as the minimum of d in
short bins; the line is the supporting line of those bin minima that lies under all of them
and is closest to them in total: the edge of their lower convex hull above the window's mean
device time (the linear programme of Moon, Skelly and Towsley, "Estimation and removal of
clock skew from network delay measurements", 1999). A least-squares line through the minima
would be wrong here: a device sampling on its own clock but delivered on the host's USB frames
has an envelope that is a staircase, flat while the two clocks stay in phase and one frame
lower each time they slip; the least-squares slope of a few steps depends on where the window
cuts them, the supporting line through the step corners does not. A sample below the line
proves the line too high, so the offset drops at once.
"""

from __future__ import annotations

import itertools
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

_LATE_RESET_S = 2.0  # samples still arriving late after this long: the clock stepped


@dataclass(frozen=True)
class ClockConfig:
    """Tuning of one stream's estimator."""

    bin_s: float = 0.5  # envelope resolution: minimum of d per bin
    # Bins used for the offset + skew fit. The envelope of a device beating against 1 ms USB
    # frames slips one frame every 1 / skew (10 s at 100 ppm, 50 s at 20 ppm): the skew is
    # only seen once the window holds two slips.
    window_s: float = 120.0
    latency_ns: int = 0  # constant transport latency of this device, from calibration
    reset_s: float = 0.5  # below the line by more: the clock jumped; above: a late sample
    min_fit_bins: int = 4  # below this, skew is taken as 0


@dataclass
class ClockState:
    """What the estimator currently believes, for diagnostics."""

    offset_ns: float  # a, at the anchor
    skew_ppm: float  # device clock rate against the host's, ppm (positive: device fast)
    bins: int
    resets: int
    drops: int  # times a sample fell below the line and moved it down


class CaptureClock:
    """Maps (device time, host arrival) of one stream to an estimated host capture time."""

    def __init__(self, config: ClockConfig | None = None) -> None:
        self.config = config or ClockConfig()
        self._bin_ns = int(self.config.bin_s * 1e9)
        self._keep = max(2, int(self.config.window_s / self.config.bin_s))
        self.resets = 0
        self.drops = 0
        self._clear()

    def _clear(self) -> None:
        self._anchor_dev: int | None = None  # device time all x are relative to
        self._anchor_d = 0  # d at the anchor, so the fitted values stay small floats
        self._bins: deque[tuple[float, float]] = deque()  # closed bins: (x at min, d min)
        self._cur_bin: int | None = None
        self._cur: tuple[float, float] | None = None
        self._a = 0.0  # offset of the line at x = 0, relative to _anchor_d
        self._s = 0.0  # skew (dimensionless)
        self._last_x = 0.0  # newest device time seen, relative to the anchor
        self._late_since: int | None = None  # arrival of the first of a run of late samples

    def reset(self) -> None:
        """Forget the fit: call when the device clock restarted or the stream reconnected."""
        self._clear()
        self.resets += 1

    def _restart(self, device_time_ns: int, arrival_ns: int) -> int:
        self.reset()
        return self.update(device_time_ns, arrival_ns)

    def state(self) -> ClockState:
        """The current fit, for /diagnostics."""
        return ClockState(
            offset_ns=self._anchor_d + self._a,
            skew_ppm=(1.0 / (1.0 + self._s) - 1.0) * 1e6,
            bins=len(self._bins),
            resets=self.resets,
            drops=self.drops,
        )

    def update(self, device_time_ns: int, arrival_ns: int) -> int:
        """Estimated host capture time (ns, host monotonic clock) of one sample."""
        if self._anchor_dev is None:
            self._anchor_dev = device_time_ns
            self._anchor_d = arrival_ns - device_time_ns
        x = float(device_time_ns - self._anchor_dev)
        d = float(arrival_ns - device_time_ns - self._anchor_d)
        line = self._a + self._s * x
        limit = self.config.reset_s * 1e9
        if d < line - limit or x < self._last_x - self._bin_ns:
            # The device clock jumped forward or went backwards (a rebooted board, a replug
            # with a new epoch): the old fit means nothing now.
            return self._restart(device_time_ns, arrival_ns)
        if d > line + limit:
            # Late: a starved host delivers its backlog seconds after capture, in a burst. That
            # says nothing about the clock, unless samples go on arriving late for a while
            # (the device clock stepped back while its counter kept going up, e.g. a board
            # that restarts and carries its count on).
            if self._late_since is None:
                self._late_since = arrival_ns
            elif arrival_ns - self._late_since > _LATE_RESET_S * 1e9:
                return self._restart(device_time_ns, arrival_ns)
            self._last_x = max(self._last_x, x)
            return device_time_ns + self._anchor_d + round(line) - self.config.latency_ns
        self._late_since = None
        self._last_x = max(self._last_x, x)
        if d < line:
            if self._cur is not None or self._bins:
                self.drops += 1
            self._a = d - self._s * x
            line = d
        self._add_to_bin(x, d)
        return device_time_ns + self._anchor_d + round(line) - self.config.latency_ns

    def _add_to_bin(self, x: float, d: float) -> None:
        b = int(x // self._bin_ns)
        if b != self._cur_bin:
            if self._cur is not None:
                self._bins.append(self._cur)
                while len(self._bins) > self._keep:
                    self._bins.popleft()
                self._refit()
            self._cur_bin = b
            self._cur = (x, d)
        elif d - self._s * x < self._cur[1] - self._s * self._cur[0]:  # type: ignore[index]
            # Lowest against the current skew, not lowest d: on a staircase envelope the bin
            # that holds a corner then keeps the corner, not any sample of the flat step.
            self._cur = (x, d)

    def _refit(self) -> None:
        pts = self._bins
        if len(pts) < self.config.min_fit_bins:
            self._s = 0.0
            self._a = min(d for _, d in pts)
            return
        self._s, self._a = supporting_line(pts)


def _lower_hull(pts: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
    """Vertices of the lower convex hull of points sorted by x (monotone chain)."""
    hull: list[tuple[float, float]] = []
    for x, y in pts:
        while len(hull) >= 2:
            (x0, y0), (x1, y1) = hull[-2], hull[-1]
            if (x1 - x0) * (y - y0) - (y1 - y0) * (x - x0) > 0:  # left turn: keep the corner
                break
            hull.pop()
        hull.append((x, y))
    return hull


def supporting_line(pts: Sequence[tuple[float, float]]) -> tuple[float, float]:
    """(slope, intercept) of the line under every point that is closest to them in total:
    the lower hull's edge above the points' mean x. At least two distinct x, sorted by x."""
    hull = _lower_hull(pts)
    mean_x = sum(x for x, _ in pts) / len(pts)
    (x0, y0), (x1, y1) = next(
        (e for e in itertools.pairwise(hull) if e[1][0] >= mean_x), (hull[-2], hull[-1])
    )
    slope = (y1 - y0) / (x1 - x0)
    return slope, y0 - slope * x0
