"""VIVE trackers: roles by serial, pose delivery, per-role tracking-loss health.

Two trackers, "reference" on the table and "wrist", report poses in the tracking system's own
frame (`lighthouse`); the reference -> wrist pose is capture's business, not this module's.
libsurvive runs in a child process (`uvta.drivers.survive_child`) so that its crashes cannot take
the recorder down: the parent reads pose records from a pipe, notices a dead child at once and
restarts it with backoff.
"""

from __future__ import annotations

import importlib
import logging
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uvta.drivers.base import (
    Device,
    DeviceError,
    Health,
    Sample,
    SampleSink,
    TrackerPose,
    monotonic_ns,
)

log = logging.getLogger(__name__)

ROLES = ("reference", "wrist")
#: Tracker backends by name, imported on first use (python-can's BACKENDS idea): the backends
#: build on this module, so it names them instead of importing them. Emulated sources (uvta.sim)
#: are built directly by the simulated rig.
BACKENDS = {
    "survive": ("uvta.drivers.survive_child", "SurviveTrackerSource"),
    "replay": ("uvta.drivers.tracker_replay", "ReplayTrackerSource"),
}
_RATE_WINDOW_NS = 1_000_000_000


@dataclass
class TrackerConfig:
    """Which tracker is which, and how poses are obtained."""

    roles: dict[str, str]  # serial -> role ("reference" | "wrist"), both roles required
    backend: str = "survive"  # a BACKENDS name, or "emulated" for a uvta.sim source
    tracking_loss_timeout_s: float = 0.25  # no tracked pose for longer -> role lost
    survive_args: list[str] = field(default_factory=list)  # libsurvive options, e.g. "--v"
    survive_path: str | None = None  # folder holding pysurvive, put on the child's sys.path
    replay_path: str | None = None  # pose file for backend "replay"
    stream_prefix: str = "tracker"

    def __post_init__(self) -> None:
        if self.backend not in (*BACKENDS, "emulated"):
            raise DeviceError(
                "tracker",
                "backend",
                f"unknown backend {self.backend!r}",
                "use " + ", ".join(BACKENDS),
            )
        seen: dict[str, str] = {}
        for serial, role in self.roles.items():
            if role not in ROLES:
                raise DeviceError(
                    "tracker", f"roles.{serial}", f"unknown role {role!r}", "use reference or wrist"
                )
            if role in seen:
                raise DeviceError(
                    "tracker",
                    "roles",
                    f"role {role!r} is given to two serials, {seen[role]} and {serial}",
                    "give each role exactly one tracker serial",
                )
            seen[role] = serial
        for role in ROLES:
            if role not in seen:
                raise DeviceError(
                    "tracker",
                    "roles",
                    f"no tracker serial has role {role!r}",
                    f"map the {role} tracker's serial (printed by libsurvive) to {role!r}",
                )
        if self.tracking_loss_timeout_s <= 0:
            raise DeviceError(
                "tracker", "tracking_loss_timeout_s", "must be positive", "use e.g. 0.25"
            )

    def serial_of(self, role: str) -> str:
        """The serial number mapped to `role`."""
        return next(s for s, r in self.roles.items() if r == role)


@dataclass
class _RoleState:
    serial: str
    last_good_ns: int  # arrival of the last tracked pose (start time before the first)
    seq: int = 0
    last_seen_ns: int | None = None
    lost_since_ns: int | None = None  # set while lost: when the outage began
    loss_events: int = 0
    lost_ns: int = 0  # total lost time of finished outages
    arrivals: deque[int] = field(default_factory=deque)


class TrackerSource(Device):
    """Base of every tracker backend: maps serials to roles and keeps per-role health.

    A subclass's thread calls `_deliver(...)` per pose and `_check_tracking(now)` now and then
    (at least every few tens of ms) so that a role that went silent is noticed.
    """

    def __init__(self, config: TrackerConfig) -> None:
        super().__init__(config.stream_prefix)
        self.config = config
        self._role_of = dict(config.roles)
        self._timeout_ns = int(config.tracking_loss_timeout_s * 1e9)
        self._unknown: dict[str, int] = {}
        self._problem = ""  # a source-level problem (dead child ...), shown before role losses
        self._problem_state = ""
        self._active = False
        self._sink: SampleSink | None = None
        self._reset(monotonic_ns())

    def _reset(self, now_ns: int) -> None:
        """Fresh per-role state at start."""
        with self._lock:
            self._states = {r: _RoleState(self.config.serial_of(r), now_ns) for r in ROLES}
            self._t_start_ns = now_ns

    def _deliver(
        self,
        serial: str,
        position: Any,
        quaternion: Any,
        tracking: bool,
        device_time_ns: int | None,
        arrival_ns: int,
    ) -> None:
        """Hand one pose to the sink under its role, or count it if the serial is unknown."""
        role = self._role_of.get(serial)
        with self._lock:
            if role is None:
                if serial not in self._unknown:
                    log.warning("tracker: ignoring unknown serial %s (not in roles)", serial)
                self._unknown[serial] = self._unknown.get(serial, 0) + 1
                return
            st = self._states[role]
            seq = st.seq
            st.seq += 1
            st.last_seen_ns = arrival_ns
            st.arrivals.append(arrival_ns)
            if tracking:
                if st.lost_since_ns is not None:  # outage over: it lasted since the last good pose
                    st.lost_ns += arrival_ns - st.lost_since_ns
                    st.lost_since_ns = None
                st.last_good_ns = arrival_ns
            self._health.received += 1
            self._health.last_seen_ns = arrival_ns
            sink = self._sink
        pose = TrackerPose(
            role,
            serial,
            np.asarray(position, dtype=np.float64),
            np.asarray(quaternion, dtype=np.float64),
            bool(tracking),
        )
        sample = Sample(f"{self.stream}/{role}", seq, device_time_ns, arrival_ns, pose)
        if sink is None:
            return
        try:
            sink(sample)
        except Exception:  # a failing consumer must not stop the trackers
            log.exception("tracker: sink raised")
            with self._lock:
                self._health.extra["sink_errors"] = (
                    int(self._health.extra.get("sink_errors", 0)) + 1
                )

    def _check_tracking(self, now_ns: int) -> None:
        """Mark roles without a tracked pose for longer than the timeout as lost."""
        with self._lock:
            if not self._active:
                return
            for st in self._states.values():
                if st.lost_since_ns is None and now_ns - st.last_good_ns > self._timeout_ns:
                    st.lost_since_ns = st.last_good_ns
                    st.loss_events += 1

    def _set_problem(self, state: str, message: str) -> None:
        """Show a source-level problem (state, one line); empty strings clear it."""
        with self._lock:
            self._problem_state, self._problem = state, message

    def health(self) -> Health:
        """A snapshot of the counters, per-role rates and tracking state included."""
        now = monotonic_ns()
        self._check_tracking(now)
        with self._lock:
            self._update_health_locked(now)
        return super().health()

    def _update_health_locked(self, now_ns: int) -> None:
        h, extra, problems = self._health, self._health.extra, []
        if self._problem:
            problems.append(self._problem)
        for role, st in self._states.items():
            while st.arrivals and now_ns - st.arrivals[0] > _RATE_WINDOW_NS:
                st.arrivals.popleft()
            span = min(_RATE_WINDOW_NS, max(now_ns - self._t_start_ns, 1))
            ongoing = now_ns - st.lost_since_ns if st.lost_since_ns is not None else 0
            lost_ns = st.lost_ns + ongoing
            extra[f"{role}_serial"] = st.serial
            extra[f"{role}_received"] = st.seq
            extra[f"{role}_rate_hz"] = round(len(st.arrivals) * 1e9 / span, 1)
            extra[f"{role}_last_seen_ns"] = st.last_seen_ns if st.last_seen_ns is not None else -1
            extra[f"{role}_tracking"] = int(st.lost_since_ns is None)
            extra[f"{role}_loss_events"] = st.loss_events
            extra[f"{role}_lost_s"] = round(lost_ns / 1e9, 3)
            if st.lost_since_ns is not None and self._active:
                gone = (now_ns - st.lost_since_ns) / 1e9
                problems.append(f"{role} tracker {st.serial}: no tracked pose for {gone:.1f} s")
        extra["unknown_serials"] = ",".join(self._unknown)
        extra["unknown_poses"] = sum(self._unknown.values())
        if self._unknown:
            problems.append(f"ignoring unknown tracker serial(s) {extra['unknown_serials']}")
        if not self._active:
            h.state = "stopped"
        elif self._problem_state:
            h.state = self._problem_state
        else:
            lost = any(st.lost_since_ns is not None for st in self._states.values())
            h.state = "degraded" if lost else "running"
        h.message = "; ".join(problems)

    def _activate(self, sink: SampleSink) -> None:
        """Common start: reset roles, remember the sink, mark running."""
        self._reset(monotonic_ns())
        with self._lock:
            self._sink = sink
            self._active = True
            self._problem = self._problem_state = ""

    def _deactivate(self) -> None:
        with self._lock:
            self._active = False
            self._health.state = "stopped"


def open_tracker_source(config: TrackerConfig) -> TrackerSource:
    """The tracker source `config.backend` names."""
    if config.backend not in BACKENDS:
        raise DeviceError(
            "tracker",
            "backend",
            f"no backend {config.backend!r} to open",
            "use " + ", ".join(BACKENDS),
        )
    module, name = BACKENDS[config.backend]
    return getattr(importlib.import_module(module), name)(config)
