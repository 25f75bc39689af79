"""The live Rerun view of a capture, fed by the recorder's `on_sample` hook.

The hook runs on the recorder's writer thread, so it only decimates (per stream, by capture
time) and appends to a bounded queue; when the viewer falls behind, the oldest queued samples
are dropped and counted, never the recording. A logging thread turns the kept samples into
the episode's own messages (a private `MessageBuilder`, so the recorder's /tf state is never
shared across threads) and hands them to the same `RerunLogger` that `uvta-review` uses.

Viewers (`capture/viewer.py`): a local native viewer when a display exists, a server on
127.0.0.1 (gRPC + web viewer, in a child process) otherwise, or any running viewer by URL.
"""

from __future__ import annotations

import collections
import contextlib
import datetime as dt
import logging
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TextIO

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from uvta.archive.topics import camera_image_topic
from uvta.capture.devices import KINDS, camera_instance
from uvta.capture.messages import MessageBuilder
from uvta.capture.rerun_log import (
    LIVE_RATES,
    Decimator,
    DeviceStatus,
    Rates,
    RerunLogger,
    Retarget,
    blueprint,
    other_cameras,
)
from uvta.capture.viewer import (
    LOOPBACK,
    ViewerError,
    ViewerServer,
    check_viewer_url,
    connect_viewer,
    has_display,
    new_recording,
    spawn_viewer,
    viewer_reachable,
)
from uvta.drivers.base import Device, Sample, TrackerPose, thread_cpu_seconds
from uvta.rig_calibration import RigCalibration

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LiveConfig:
    """How much the live view shows and buffers."""

    rates: Rates = LIVE_RATES
    queue_size: int = 256  # samples waiting for the logging thread; beyond this the oldest go
    health_interval_s: float = 1.0
    series_latency_s: float = 0.1  # time-series rows are sent in batches this often
    reference_hz: float = 2.0  # the reference tracker stands on the table: rarely needed


@dataclass
class LiveStats:
    """What the hook saw and what reached the viewer."""

    offered: int = 0  # samples the recorder handed to the hook
    queued: int = 0  # kept by decimation
    dropped: int = 0  # kept, but pushed out of a full queue before they were logged
    logged: int = 0  # samples logged to the viewer
    errors: int = 0  # samples the logging thread failed on


def builder_for(calibration: RigCalibration | None) -> MessageBuilder:
    """A /tf builder placing wrist and camera as the recorder does for this calibration."""
    if calibration is None:
        return MessageBuilder(np.eye(4), np.eye(4))  # uncalibrated: raw frames
    return MessageBuilder(calibration.wrist_T_tracker, calibration.wrist_T_camera)


class LiveView:
    """Decimates samples on the writer thread and logs them to Rerun from its own thread."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        builder: MessageBuilder,
        devices: Sequence[Device] = (),
        config: LiveConfig | None = None,
        retarget: Retarget | None = None,
        closers: Sequence[Callable[[], None]] = (),
        viewer_url: str | None = None,
        layout: rrb.Blueprint | None = None,
    ) -> None:
        self.rec = rec
        self.config = config or LiveConfig()
        self.stats = LiveStats()
        self._builder = builder
        self._devices = list(devices)
        self._logger = RerunLogger(rec, self.config.rates, retarget)
        rates = self.config.rates
        image = Decimator(rates.image_hz)
        series = Decimator(rates.series_hz)
        pose = Decimator(rates.transform_hz)
        self._keep_reference = Decimator(self.config.reference_hz).keep
        # each device kind is decimated at the rate its registry row names
        keep = {"image": image.keep, "series": series.keep, "pose": pose.keep}
        self._keep_by_type = {k.payload: keep[k.live] for k in KINDS.values()}
        # deque.append is atomic and cheap; with maxlen a full queue drops its oldest item.
        self._queue: collections.deque[tuple[Sample, int]] = collections.deque(
            maxlen=self.config.queue_size
        )
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._closers = list(closers)
        self._last_ns = 0
        self._tid = 0  # native id of the logging thread, for its CPU time
        self._cpu_prev: tuple[float, float] | None = None
        # While the viewer at `viewer_url` does not answer, samples are dropped here: the SDK
        # would otherwise buffer them in this process without bound until it came back.
        self._viewer_url = viewer_url
        self._layout = layout
        self.viewer_up = True

    # -- the recorder's writer thread -----------------------------------------------------------
    def on_sample(self, sample: Sample, capture_ns: int) -> None:
        """The recorder hook: decimate and enqueue; never blocks, never raises."""
        stats = self.stats
        stats.offered += 1
        try:
            p = sample.payload
            keep = self._keep_by_type.get(type(p))
            if keep is not None and type(p) is TrackerPose and p.role == "reference":
                keep = self._keep_reference  # it only anchors the world frame
            if keep is None or not keep(sample.stream, capture_ns):
                return
            q = self._queue
            if len(q) == q.maxlen:
                stats.dropped += 1
            q.append((sample, capture_ns))
            stats.queued += 1
        except Exception:  # the live view must never cost the recording a sample
            stats.errors += 1

    # -- life cycle -------------------------------------------------------------------------------
    def start(self) -> LiveView:
        """Log the static layout and start the logging thread."""
        self._logger.log_static()
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        """Log what is queued, stop, flush and disconnect the viewer; safe twice."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        if self.viewer_up:  # flushing towards a viewer that is gone only waits
            with contextlib.suppress(Exception):
                self.rec.flush(timeout_sec=timeout_s)
        with contextlib.suppress(Exception):
            self.rec.disconnect()
        while self._closers:
            with contextlib.suppress(Exception):
                self._closers.pop()()

    # -- the logging thread -----------------------------------------------------------------------
    @property
    def cpu_s(self) -> float:
        """CPU time the logging thread has used so far."""
        return thread_cpu_seconds([self._tid]) if self._tid else 0.0

    def _run(self) -> None:
        self._tid = threading.get_native_id()
        next_health = next_flush = time.monotonic()
        prev: dict[str, tuple[float, int]] = {}
        while True:
            try:
                sample, t = self._queue.popleft()
            except IndexError:
                if self._stop.is_set():
                    break
                time.sleep(0.01)  # polling keeps the writer's side to a bare append
            else:
                if self.viewer_up:
                    self._log_sample(sample, t)
                else:
                    self.stats.dropped += 1
            now = time.monotonic()
            if now >= next_flush and self.viewer_up:  # series go out in batches, this late
                next_flush = now + self.config.series_latency_s
                self._flush()
            if now >= next_health:
                next_health = now + self.config.health_interval_s
                self._watch_viewer()
                if self.viewer_up:
                    self._log_health(now, prev)
        self._flush()

    def _watch_viewer(self) -> None:
        if self._viewer_url is None:
            return
        up = viewer_reachable(self._viewer_url)
        if up == self.viewer_up:
            return
        self.viewer_up = up
        if not up:
            log.warning(
                "live view: no viewer at %s; not sending until it is back", self._viewer_url
            )
            return
        log.warning("live view: viewer at %s is back", self._viewer_url)
        with contextlib.suppress(Exception):  # a restarted viewer lost the layout and names
            self._logger.log_static()
            if self._layout is not None:
                self.rec.send_blueprint(self._layout)

    def _flush(self) -> None:
        try:
            self._logger.flush()
        except Exception as e:
            log.warning("live view: series not shown: %s", e)

    def _log_sample(self, sample: Sample, t: int) -> None:
        try:
            for out in self._builder.build(sample, t):
                self._logger.log(out.topic, out.message, t)
            self.stats.logged += 1
            self._last_ns = max(self._last_ns, t)
        except Exception as e:
            self.stats.errors += 1
            if self.stats.errors == 1:
                log.warning("live view: %s sample not shown: %s", sample.stream, e)

    def _log_health(self, now: float, prev: dict[str, tuple[float, int]]) -> None:
        try:
            rows = []
            for d in self._devices:
                h = d.health()
                t0, n0 = prev.get(d.stream, (now, h.received))
                prev[d.stream] = (now, h.received)
                rate = (h.received - n0) / (now - t0) if now > t0 else 0.0
                rows.append(
                    DeviceStatus(
                        d.stream, h.state, rate, h.received, h.dropped, h.crc_errors, h.message
                    )
                )
            s = self.stats
            t0, n0 = prev.get("live view", (now, s.logged))
            prev["live view"] = (now, s.logged)
            rate = (s.logged - n0) / (now - t0) if now > t0 else 0.0
            state = "running" if not s.dropped else "behind"
            rows.append(DeviceStatus("live view", state, rate, s.logged, s.dropped))
            cpu = self.cpu_s
            t0, c0 = self._cpu_prev or (now, cpu)
            self._cpu_prev = (now, cpu)
            share = (cpu - c0) / (now - t0) if now > t0 else 0.0
            r = self.config.rates
            self._logger.at_time(self._last_ns or time.time_ns())
            self._logger.log_health(
                rows,
                f"Live view: images {_hz(r.image_hz)}, series {_hz(r.series_hz)}, 3-D "
                f"{_hz(r.spatial_hz)} (the recording keeps every sample); its logging thread "
                f"uses {100 * share:.0f}% of a core.",
            )
        except Exception as e:
            log.warning("live view: health not shown: %s", e)


def _hz(rate: float | None) -> str:
    return "all" if rate is None else f"{rate:g} Hz"


def open_live(
    url: str | None,
    builder: MessageBuilder,
    devices: Sequence[Device] = (),
    *,
    retarget: Retarget | None = None,
    config: LiveConfig | None = None,
    out: TextIO = sys.stderr,
    bind: str = LOOPBACK,
    port: int | None = None,
) -> LiveView:
    """A started live view: to `url`, else a local viewer with a display, else served."""
    if url:
        try:
            check_viewer_url(url)
        except ViewerError as e:
            raise ViewerError(f"--live-url {e}") from None
        if not viewer_reachable(url):
            raise ViewerError(
                f"--live-url {url}: no Rerun viewer answers there; start one (`rerun`) "
                "or use --live"
            )
    rec = new_recording(f"live-{dt.datetime.now():%Y%m%dT%H%M%S}", "uvta live capture")
    streams = (d.stream for d in devices if d.stream.startswith("camera/"))
    cameras = other_cameras(camera_image_topic(camera_instance(s)) for s in streams)
    bp = blueprint(live=True, sharpa=retarget is not None, cameras=cameras)
    closers: list[Callable[[], None]] = []
    if url:
        connect_viewer(rec, url, bp)
        print(f"live view: streaming to {url}", file=out)
    elif has_display():
        url = spawn_viewer(rec, bp)
        print("live view: streaming to a local Rerun viewer", file=out)
    else:
        server = ViewerServer(web_port=port or 9090, bind=bind, exact_port=port is not None)
        closers.append(server.close)
        url = server.grpc_url
        connect_viewer(rec, url, bp)
        if server.no_auth_line():
            print(f"live view: open {server.web_url} in a browser; {server.no_auth_line()}",
                  file=out)  # fmt: skip
        else:
            print(
                f"live view: open {server.web_url} in a browser "
                f"(served on 127.0.0.1 only; from another machine: ssh -L "
                f"{server.web_port}:127.0.0.1:{server.web_port} -L "
                f"{server.grpc_port}:127.0.0.1:{server.grpc_port} HOST)",
                file=out,
            )
    view = LiveView(rec, builder, devices, config, retarget, closers, viewer_url=url, layout=bp)
    return view.start()
