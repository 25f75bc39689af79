"""Drivers -> host clock -> episode file: the recorder's one writer thread.

Drivers hand samples to `Recorder.sink` from their own threads; the sink only enqueues, so
no driver ever waits on the disk. The writer thread stamps each sample with its estimated
capture time, turns it into messages and writes them to the open episode. Between episodes
samples are not written, but the clock estimators keep learning so that the first second of
an episode is as well timed as the rest.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from uvta.archive.durable import DurableCounts
from uvta.archive.schema import PosesInFrame, SharpaJoints
from uvta.archive.topics import DERIVED_METADATA, DIAGNOSTICS, FINGERTIPS, SHARPA_JOINTS
from uvta.archive.writer import EpisodeFileConfig, EpisodeWriteError, EpisodeWriter
from uvta.capture.diagnostics import EpisodeDiagnostics
from uvta.capture.fault_watch import FaultWatch
from uvta.capture.messages import MessageBuilder
from uvta.capture.open_episode import OpenEpisode
from uvta.capture.retarget import OnlineRetargeter
from uvta.capture.retarget import messages as retarget_messages
from uvta.capture.stamping import CaptureStamper
from uvta.capture.summary import EpisodeSummary, device_drops
from uvta.drivers.base import Device, ExoReading, Sample, TrackerPose

log = logging.getLogger(__name__)

_DIAG_INTERVAL_NS = 1_000_000_000
_IDLE_NS = 100_000_000  # no sample for this long: the writer is not behind anything
_STOP_WAIT_S = 20.0  # how long stopping an episode waits for a writer that fell behind
_POLL_NS = 100_000_000  # device health is looked at this often while recording


class Recorder:
    """Runs the devices and writes what they deliver into episode files."""

    def __init__(
        self,
        devices: list[Device],
        builder: MessageBuilder,
        latency_ns: dict[str, int] | None = None,
        file_config: EpisodeFileConfig | None = None,
        on_sample: Callable[[Sample, int], None] | None = None,
        retargeter: OnlineRetargeter | None = None,
    ) -> None:
        self.devices = devices
        self.retargeter = retargeter  # exo -> Sharpa joints, written as derived channels
        self.builder = builder
        self.file_config = file_config or EpisodeFileConfig()
        self._stamper = CaptureStamper({d.stream: d.device_clock for d in devices},
                                       latency_ns or {})  # fmt: skip
        self._queue: queue.SimpleQueue[Sample | None] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._episode: OpenEpisode | None = None
        self._thread: threading.Thread | None = None
        self._started: list[Device] = []
        self._on_sample = on_sample  # e.g. the live view; must not block
        # One offset maps the monotonic host clock to epoch time for the whole session.
        self.epoch_offset_ns = time.time_ns() - time.monotonic_ns()
        self.backlog_peak = 0
        self.writer_cpu_s = 0.0
        self._last_arrival = 0  # newest host arrival the writer has handled (monotonic ns)
        self.sample_errors = 0  # samples the writer failed on (logged, episode degraded)
        self._urgent: _Call | None = None  # work that may not wait for the backlog
        self._urgent_skipped = 0
        self._faults = FaultWatch(devices)

    # -- life cycle -------------------------------------------------------------------------
    def start(self) -> None:
        """Start the writer thread and every device; a device that cannot start stops all."""
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()
        try:
            for d in self.devices:
                d.start(self.sink)
                self._started.append(d)
        except BaseException:
            self.close()
            raise

    def close(self) -> EpisodeSummary | None:
        """Finish any open episode, stop the devices and the writer thread."""
        summary = self.stop_episode() if self._episode else None
        for d in reversed(self._started):
            try:
                d.stop()
            except Exception as e:  # a device that fails to stop must not lose the others
                log.warning("%s: stop failed: %s", d.stream, e)
        self._started.clear()
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(timeout=10)
            self._thread = None
        if self.retargeter is not None:
            self.retargeter.close()
        return summary

    def sink(self, sample: Sample) -> None:
        """Called by drivers from their threads: enqueue only."""
        self._queue.put(sample)

    # -- episodes ---------------------------------------------------------------------------
    def start_episode(
        self,
        path: Path,
        metadata: dict[str, dict[str, str]],
        attachments: list[tuple[str, bytes, str]] = (),
    ) -> None:
        """Open a new episode file; samples arriving from now on go into it."""
        writer = EpisodeWriter(path, self.file_config)
        now = self.now_ns()
        for name, data in metadata.items():
            writer.add_metadata(name, data)
        writer.add_metadata("uvta.clock", self.clock_metadata())
        for name, data, media_type in attachments:
            writer.add_attachment(name, data, media_type, now)
        if self.retargeter is not None:  # derived channels, marked as such
            writer.channel(FINGERTIPS, PosesInFrame, DERIVED_METADATA)
            writer.channel(SHARPA_JOINTS, SharpaJoints, DERIVED_METADATA)
        health = {d.stream: d.health() for d in self.devices}
        diagnostics = EpisodeDiagnostics(
            self.devices, self._stamper.state, health, now - self.epoch_offset_ns
        )
        ep = OpenEpisode(
            writer=writer, start_ns=now, health_at_start=health, diagnostics=diagnostics
        )
        ep.durable = DurableCounts(
            writer, lambda: {k: dataclasses.replace(v) for k, v in ep.streams.items()}
        )
        ep.faults = self._faults.begin(now, health)
        with self._lock:
            self._episode = ep

    def stop_episode(self, wait_s: float = _STOP_WAIT_S) -> EpisodeSummary:
        """Close the open episode after everything already received is written.

        A writer that fell far behind (a starved machine) gets `wait_s`; then the episode
        ends where the writer is, and the samples it had not reached are reported missing.
        """
        if self._episode is None:
            raise RuntimeError("no episode is being recorded")
        thread = self._thread
        if thread is None or not thread.is_alive():
            return self._finish_episode()
        # The writer thread owns the file: it closes it, after the samples queued before now.
        call = _Call(self._finish_episode)
        self._queue.put(call)  # type: ignore[arg-type]
        if not call.done.wait(wait_s):
            log.warning("recorder %d samples behind: ending the episode", self._queue.qsize())
            self._urgent = call  # run before the writer's next sample
        while not call.done.wait(1.0):
            if not thread.is_alive():  # the writer died: nobody else will close the file
                call.run()
        if call.error is not None:
            raise call.error
        return call.result

    def _finish_episode(self) -> EpisodeSummary:
        with self._lock:
            ep, self._episode = self._episode, None
        if ep is None:
            raise RuntimeError("no episode is being recorded")
        now = self.now_ns()
        if self._urgent_skipped:
            ep.faults.recorder(
                f"recorder fell behind: the last {self._urgent_skipped} samples received "
                "were not written",
                now,
                self._urgent_skipped,
            )
            self._urgent_skipped = 0
        if not ep.error:
            self._faults.poll(self.now_ns())
            self._faults.silent_at_end(self._last_arrival, self.epoch_offset_ns)
        self._faults.end()
        ep.faults.close_all(now)
        if not ep.error:
            with contextlib.suppress(EpisodeWriteError):  # a failing file: reported below
                self._write_diagnostics(ep, time.monotonic_ns())
        summary = ep.summary(self.devices)
        if not ep.error:
            try:
                ep.writer.add_metadata("uvta.summary", summary.as_metadata())
                ep.writer.close()
            except EpisodeWriteError as e:
                self._fail(ep, e)
                summary = ep.summary(self.devices)
        if not ep.writer.closed:  # a file that could not even be salvaged: repair finds it
            ep.writer.abandon()
        with contextlib.suppress(OSError):
            summary.file_bytes = ep.writer.path.stat().st_size
        return summary

    def episode_drops(self) -> dict[str, int]:
        """Per device, the samples lost in the open episode so far, as its table will count
        them (empty with no episode open)."""
        ep = self._episode
        if ep is None:
            return {}
        return device_drops(self.devices, ep.health_at_start, list(ep.faults.windows))

    def drain(self, timeout_s: float = 10.0) -> None:
        """Wait until the writer has handled everything enqueued so far."""
        call = _Call(lambda: None)
        self._queue.put(call)  # type: ignore[arg-type]
        if not call.done.wait(timeout_s):
            log.warning("recorder backlog did not drain within %.0f s", timeout_s)

    @property
    def recording(self) -> bool:
        """Whether an episode is open."""
        return self._episode is not None

    def now_ns(self) -> int:
        """Epoch nanoseconds on the session's host clock."""
        return time.monotonic_ns() + self.epoch_offset_ns

    def clock_metadata(self) -> dict[str, str]:
        """How the file's times were made: epoch offset, per-device clock kind and latency."""
        # epoch ns = monotonic ns + epoch_offset_ns
        return {"epoch_offset_ns": str(self.epoch_offset_ns), **self._stamper.metadata()}

    # -- the writer thread --------------------------------------------------------------------
    def _run(self) -> None:
        t_cpu = time.thread_time()
        next_diag = time.monotonic_ns() + _DIAG_INTERVAL_NS
        next_poll = 0
        while True:
            urgent, self._urgent = self._urgent, None
            if urgent is not None and not urgent.done.is_set():
                self._urgent_skipped = self._queue.qsize()
                urgent.run()
            try:
                item = self._queue.get(timeout=0.1)
            except queue.Empty:
                item = _IDLE
            if item is None:
                break
            if isinstance(item, _Call):
                item.run()
            elif item is not _IDLE:
                try:
                    self._handle(item)
                except Exception as e:  # one bad sample must not stop the writer (and all)
                    self._sample_failed(item, e)
                self.backlog_peak = max(self.backlog_peak, self._queue.qsize())
            now = time.monotonic_ns()
            ep = self._episode
            if self.retargeter is not None:
                self._write_retargeted(ep)
            if ep is not None and not ep.error:
                try:
                    if now >= next_poll:
                        next_poll = now + _POLL_NS
                        self._faults.poll(now + self.epoch_offset_ns)
                    if now >= next_diag:
                        self._write_diagnostics(ep, now)
                    ep.writer.maybe_flush()
                except EpisodeWriteError as e:
                    self._fail(ep, e)
            if now >= next_diag:
                next_diag = now + _DIAG_INTERVAL_NS
            self.writer_cpu_s = time.thread_time() - t_cpu

    def _handle(self, sample: Sample) -> None:
        capture = self._stamper.capture_time_ns(sample) + self.epoch_offset_ns
        self._last_arrival = max(self._last_arrival, sample.host_arrival_ns)
        if self._on_sample is not None:
            self._on_sample(sample, capture)
        ep = self._episode
        if (
            self.retargeter is not None
            and ep is not None
            and isinstance(sample.payload, ExoReading)
        ):
            self.retargeter.submit(sample, capture)
        written = ep is not None and sample.stream in ep.streams
        self._faults.sample(sample.stream, sample.seq, capture, sample.host_arrival_ns, written)
        if ep is None or ep.error:
            if isinstance(sample.payload, TrackerPose):  # keep the /tf state current
                for _ in self.builder.build(sample, capture):
                    pass
            if ep is not None and ep.error:
                w = ep.faults.get("recorder", "recorder")
                if w is not None:
                    w.lost, w.end_ns = w.lost + 1, max(w.end_ns, capture)
            return
        arrival = sample.host_arrival_ns + self.epoch_offset_ns
        # counted first: a write may flush, and the durable counts must include this sample
        st = ep.streams[sample.stream]
        st.samples += 1
        st.first_ns = capture if st.first_ns is None else st.first_ns
        st.last_ns = capture
        try:
            for out in self.builder.build(sample, capture):
                ep.writer.write(out.topic, out.message, arrival, capture)
        except EpisodeWriteError as e:
            self._fail(ep, e)

    def _write_retargeted(self, ep: OpenEpisode | None) -> None:
        results = self.retargeter.drain()  # type: ignore[union-attr]
        if ep is None or ep.error or not results:
            return
        names = self.retargeter.joint_names  # type: ignore[union-attr]
        log_time = self._last_arrival + self.epoch_offset_ns
        try:
            for r in results:
                for topic, msg in retarget_messages(r, names):
                    ep.writer.write(topic, msg, log_time, r.capture_ns)
        except EpisodeWriteError as e:
            self._fail(ep, e)

    def _sample_failed(self, sample: Sample, e: Exception) -> None:
        self.sample_errors += 1
        if self.sample_errors == 1:
            log.exception("%s: sample could not be recorded", sample.stream)
        ep = self._episode
        problem = f"{sample.stream}: samples could not be recorded ({type(e).__name__}: {e})"
        if ep is not None and problem not in ep.problems:
            ep.problems.append(problem)

    def _fail(self, ep: OpenEpisode, e: EpisodeWriteError) -> None:
        ep.fail(e, self.now_ns(), self.devices)

    def _write_diagnostics(self, ep: OpenEpisode, now_mono: int) -> None:
        msg = ep.diagnostics.message(now_mono, self.epoch_offset_ns, ep.faults.take_dirty())
        # Logged at the arrival time the writer has reached: a writer running behind must not
        # stamp them ahead of the samples still queued, which the never-decreasing log_time
        # would then clamp forward. With nothing arriving, they are logged now.
        idle = self._queue.empty() and now_mono - self._last_arrival > _IDLE_NS
        log_time = now_mono if idle else self._last_arrival
        ep.writer.write(
            DIAGNOSTICS,
            msg,
            log_time + self.epoch_offset_ns,
            now_mono + self.epoch_offset_ns,
        )


class _Call:
    """Work for the writer thread, run in queue order; the caller waits on `done`."""

    def __init__(self, fn: Callable[[], Any]) -> None:
        self.fn = fn
        self.done = threading.Event()
        self.result: Any = None
        self.error: BaseException | None = None

    def run(self) -> None:
        if self.done.is_set():  # already run ahead of its place in the queue
            return
        try:
            self.result = self.fn()
        except BaseException as e:  # handed to the waiting caller
            self.error = e
        finally:
            self.done.set()


_IDLE = object()
