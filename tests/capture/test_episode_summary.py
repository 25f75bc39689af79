"""The episode table and /diagnostics say what the file holds: duration and rates over the
recorded span, the status line's drops are the episode's (as the table counts them), the
first /diagnostics of a later episode does not fold the idle gap before it into its rates,
and no fault window starts before its episode."""

from __future__ import annotations

import io
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from uvta.archive.reader import open_episode
from uvta.archive.topics import DIAGNOSTICS, FSR
from uvta.capture.messages import MessageBuilder
from uvta.capture.recorder import Recorder
from uvta.capture.status import StatusLine, print_summary
from uvta.capture.summary import EpisodeSummary
from uvta.drivers.base import Device, FsrReading, Sample, SampleSink
from uvta.drivers.fsr import FsrConfig, FsrDriver
from uvta.sim.fsr_emulator import FsrEmulator, FsrEmulatorConfig

MS = 1_000_000
S = 1_000_000_000


@dataclass
class Two:
    """Two episodes from one real FSR board (emulated on a pty) with an idle gap between;
    the board lost 50 frames in the gap."""

    first: EpisodeSummary
    second: EpisodeSummary
    status_in_second: str  # the status line as shown while the second one recorded
    idle_s: float


@pytest.fixture(scope="module")
def two(tmp_path_factory: pytest.TempPathFactory) -> Two:
    out = tmp_path_factory.mktemp("two")
    emu = FsrEmulator(FsrEmulatorConfig(rate_hz=1000), workdir=out / "emu").start()
    driver = FsrDriver(FsrConfig(port=emu.port, rate_hz=1000))
    rec = Recorder([driver], MessageBuilder(np.eye(4), np.eye(4)))
    status = StatusLine(io.StringIO())
    idle_s = 3.0
    try:
        rec.start()
        time.sleep(1.0)
        rec.start_episode(out / "first.mcap", {"uvta.session": {"task": "t"}})
        time.sleep(1.5)
        first = rec.stop_episode()
        t_idle = time.monotonic()
        dropped = driver.health().dropped
        emu.drop(50)
        deadline = time.monotonic() + 10.0
        while driver.health().dropped < dropped + 50 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert driver.health().dropped >= dropped + 50, "the board's drop never showed"
        time.sleep(max(0.0, idle_s - (time.monotonic() - t_idle)))
        rec.start_episode(out / "second.mcap", {"uvta.session": {"task": "t"}})
        status.line(rec, time.monotonic())
        time.sleep(1.5)
        line = status.line(rec, time.monotonic())
        second = rec.stop_episode()
    finally:
        rec.close()
        emu.stop()
    return Two(first, second, line, idle_s)


def _fsr_capture_ns(path: Path) -> np.ndarray:
    return np.array([m.publish_time_ns for m in open_episode(path).messages([FSR], decode=False)])


def test_first_diagnostics_of_a_later_episode_count_from_its_start(two: Two) -> None:
    diags = list(open_episode(two.second.path).messages([DIAGNOSTICS]))
    assert len(diags) >= 2
    for d in diags:
        [fsr] = [h for h in d.message.devices if h.name == "fsr"]
        # the board sends 1000 frames a second; the idle gap before this episode held
        # ~idle_s thousand more, which must not show as a rate (nor as CPU over 100%)
        assert 700 < fsr.rate_hz < 1300, (fsr.rate_hz, two.idle_s)
        assert 0.0 <= fsr.cpu_fraction < 1.0, fsr.cpu_fraction


def test_duration_and_rates_are_those_of_the_recorded_span(two: Two) -> None:
    for s in (two.first, two.second):
        capture = _fsr_capture_ns(s.path)
        span_s = (capture[-1] - capture[0]) / S
        assert s.duration_s == pytest.approx(span_s, abs=0.002)
        assert s.streams["fsr"].samples == len(capture)
        assert 950 < s.rate("fsr") < 1050, s.rate("fsr")
        out = io.StringIO()
        print_summary(s, out)
        assert f"{span_s:.1f} s" in out.getvalue().splitlines()[1]


def test_the_status_line_shows_the_episodes_drops_as_the_table(two: Two) -> None:
    # 50 frames were lost between the episodes: neither the second episode's table nor its
    # status line counts them
    shown = int(re.search(r"fsr\s+\d+/s drop (\d+)", two.status_in_second).group(1))  # type: ignore[union-attr]
    assert shown == two.second.drops["fsr"] == 0, two.status_in_second
    assert not two.second.degraded, two.second.problems


class Board(Device):
    """A 1 kHz board whose frames reach the sink when the test says: `send(seqs)` hands over
    those frames, captured `age_ms` ago and on (a starved process delivering late)."""

    def __init__(self) -> None:
        super().__init__("fsr")
        self.sink: SampleSink | None = None

    def _open(self, sink: SampleSink) -> list:
        self.sink = sink
        self._note(state="running")
        return []  # frames arrive through send(), on the test's thread

    def send(self, seqs: range, age_ms: int = 0) -> None:
        t0, counts = time.monotonic_ns() - age_ms * MS, np.zeros(20, np.uint16)
        for k in seqs:
            t = t0 + (k - seqs.start) * MS
            self.sink(Sample("fsr", k, t, t, FsrReading(counts)))  # type: ignore[misc]


def _recorder(board: Board) -> Recorder:
    board.device_clock = "host"  # the test's stamps are the capture times
    rec = Recorder([board], MessageBuilder(np.eye(4), np.eye(4)))
    rec.start()
    return rec


def test_a_writer_behind_reports_the_span_it_wrote(tmp_path: Path) -> None:
    board = Board()
    rec = _recorder(board)
    try:
        rec.start_episode(tmp_path / "ep.mcap", {"uvta.session": {"task": "t"}})
        # 20 s of frames, captured before the episode opened, with 500 lost in the middle
        board.send(range(0, 10_000), age_ms=20_500)
        board.send(range(10_500, 20_500), age_ms=10_000)
        summary = rec.stop_episode(wait_s=60.0)
    finally:
        rec.close()
    capture = _fsr_capture_ns(summary.path)
    assert len(capture) == 20_000
    span_s = (capture[-1] - capture[0]) / S
    assert span_s > 20.0
    assert summary.duration_s == pytest.approx(span_s, abs=0.002)
    assert summary.rate("fsr") == pytest.approx(20_000 / span_s, rel=1e-3)
    [w] = summary.faults
    assert w.lost == 500
    assert summary.started_ns <= capture[0] <= w.start_ns  # the table's 0 s is the first frame


def test_a_gap_across_the_start_is_counted_from_the_start(tmp_path: Path) -> None:
    board = Board()
    rec = _recorder(board)
    try:
        board.send(range(0, 100), age_ms=100)  # before the episode: not written
        rec.drain()
        time.sleep(0.2)
        rec.start_episode(tmp_path / "ep.mcap", {"uvta.session": {"task": "t"}})
        time.sleep(0.6)
        board.send(range(600, 900), age_ms=300)  # frames 100..599 never came
        summary = rec.stop_episode()
    finally:
        rec.close()
    [w] = summary.faults
    assert w.start_ns >= summary.started_ns, (w, summary.started_ns)
    # of the 500 lost, those due before the episode opened (about 200 ms of them) are not its
    # loss: the gap is shared out by time
    assert 100 < w.lost < 500, w
    out = io.StringIO()
    print_summary(summary, out)
    assert " -" not in out.getvalue().split("fault window")[1], out.getvalue()
