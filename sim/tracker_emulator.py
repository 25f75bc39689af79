"""Tracker emulators: scripted scene poses, in-process or in a crashable child process.

The child logs what it sent in the pose file format of `uvta.drivers.tracker_replay`.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import resource
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from uvta.drivers.base import SampleSink, monotonic_ns
from uvta.drivers.survive_child import ChildLink, ChildTrackerSource
from uvta.drivers.tracker import ROLES, TrackerConfig, TrackerSource
from uvta.drivers.tracker_replay import PoseFileWriter
from uvta.sim.scene import Scene, SceneConfig

DEFAULT_SERIALS = {"reference": "LHR-5EED0001", "wrist": "LHR-5EED0002"}
SYNTHETIC_CHILD_TARGET = "uvta.sim.tracker_emulator:run_synthetic_child"
LOSS_MODES = ("silent", "flag")  # no poses at all | poses flagged tracking=False


@dataclass(frozen=True)
class SentPose:
    """One pose as the emulator sent it."""

    role: str
    serial: str
    seq: int
    true_time_ns: int  # scene time of the pose
    position: np.ndarray
    quaternion: np.ndarray
    tracking: bool


class PoseGenerator:
    """Noisy scene poses of both trackers at a given scene time, with scripted losses."""

    def __init__(
        self,
        scene: Scene,
        serials: dict[str, str],
        noise_position_m: float = 1e-4,
        noise_rotation_rad: float = math.radians(0.01),
        seed: int = 0,
    ) -> None:
        self.scene = scene
        self.serials = dict(serials)
        self._sigma_p = noise_position_m
        self._sigma_r = noise_rotation_rad
        self._rng = np.random.default_rng(seed)
        self._losses: list[tuple[str, int, int, str]] = []  # role, start ns, end ns, mode
        self._last_good: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def lose(self, role: str, start_ns: int, seconds: float, mode: str = "silent") -> None:
        """Lose tracking of `role` for `seconds` from scene time `start_ns`."""
        if role not in ROLES or mode not in LOSS_MODES:
            raise ValueError(f"role must be one of {ROLES}, mode one of {LOSS_MODES}")
        self._losses.append((role, start_ns, start_ns + int(seconds * 1e9), mode))

    def poses(self, t_ns: int) -> list[tuple[str, np.ndarray, np.ndarray, bool]]:
        """(role, position, quaternion xyzw, tracking) of each tracker that reports at t_ns."""
        modes = {
            role: next((m for r, a, b, m in self._losses if r == role and a <= t_ns < b), None)
            for role in ROLES
        }
        live = [r for r in ROLES if modes[r] != "silent"]
        if not live:
            return []
        poses = np.stack([self.scene.tracker_pose(r, t_ns / 1e9) for r in live])
        quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # one call: scipy is per-call slow
        noisy = _small_rotations(self._rng.normal(0.0, self._sigma_r, (len(live), 3)), quats)
        out = []
        for role, pose, q in zip(live, poses, noisy, strict=True):
            if modes[role] == "flag" and role in self._last_good:
                out.append((role, *self._last_good[role], False))  # a stale, untracked pose
                continue
            p = pose[:3, 3] + self._rng.normal(0.0, self._sigma_p, 3)
            self._last_good[role] = (p, q)
            out.append((role, p, q, modes[role] is None))
        return out


def _small_rotations(rotvecs: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Quaternions (n, 4; x, y, z, w) of the small rotations `rotvecs` (n, 3) after `q`."""
    d = np.hstack([rotvecs / 2.0, np.ones((len(q), 1))])
    d /= np.linalg.norm(d, axis=1, keepdims=True)  # exact to O(|rotvec|^3), far below noise
    (x1, y1, z1, w1), (x2, y2, z2, w2) = d.T, q.T  # Hamilton product d * q, written out:
    out = np.stack(  # np.cross and scipy cost ~100 us a call, this a few
        [
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        ],
        axis=1,
    )
    return out / np.linalg.norm(out, axis=1, keepdims=True)


class SyntheticTrackerSource(TrackerSource):
    """Scene poses of both trackers at `rate_hz` on an in-process thread."""

    def __init__(
        self,
        scene: Scene,
        rate_hz: float = 250.0,
        serials: dict[str, str] | None = None,
        noise_position_m: float = 1e-4,
        noise_rotation_rad: float = math.radians(0.01),
        seed: int = 0,
        config: TrackerConfig | None = None,
    ) -> None:
        if serials is None:
            serials = {r: config.serial_of(r) for r in ROLES} if config else dict(DEFAULT_SERIALS)
        if config is None:
            config = TrackerConfig({s: r for r, s in serials.items()}, backend="emulated")
        super().__init__(config)
        self.rate_hz = rate_hz
        self.generator = PoseGenerator(scene, serials, noise_position_m, noise_rotation_rad, seed)
        self.sent: list[SentPose] = []
        self._sent_seq = dict.fromkeys(ROLES, 0)
        self._period_ns = 1e9 / rate_hz
        self._next_tick = 0
        self._tick_lock = threading.Lock()

    def lose_tracking(self, role: str, seconds: float, mode: str = "silent") -> None:
        """Lose tracking of `role` for `seconds` from the next tick on."""
        with self._tick_lock:  # so the tick being emitted right now is not half in, half out
            self.generator.lose(role, round(self._next_tick * self._period_ns), seconds, mode)

    def _open(self, sink: SampleSink) -> list[tuple[str, Callable[[], None]]]:
        self._activate(sink)
        return [(f"{self.stream}-synthetic", self._run)]

    def _close(self) -> None:
        self._deactivate()

    def _run(self) -> None:
        t0 = monotonic_ns() - self._next_tick * self._period_ns  # a restart carries on
        while not self._stop_event.is_set():
            now = monotonic_ns()
            while t0 + self._next_tick * self._period_ns <= now:  # catch up after a stall
                with self._tick_lock:
                    self._emit(round(self._next_tick * self._period_ns))
                    self._next_tick += 1
            self._check_tracking(now)
            due = t0 + self._next_tick * self._period_ns
            self._stop_event.wait(max(0.0, (due - monotonic_ns()) / 1e9))

    def _emit(self, t_ns: int) -> None:
        for role, p, q, tracking in self.generator.poses(t_ns):
            serial = self.generator.serials[role]
            self.sent.append(SentPose(role, serial, self._sent_seq[role], t_ns, p, q, tracking))
            self._sent_seq[role] += 1
            self._deliver(serial, p, q, tracking, t_ns, monotonic_ns())


def _no_core_dump() -> None:
    """A deliberate crash should not leave a core file behind."""
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    with contextlib.suppress(OSError, AttributeError):  # PR_SET_DUMPABLE=0: piped core_pattern
        ctypes.CDLL(None).prctl(4, 0, 0, 0, 0)


def _crash(how: str) -> None:
    _no_core_dump()
    if how == "abort":
        os.abort()
    os.kill(os.getpid(), signal.Signals[how])
    time.sleep(5.0)  # a caught or ignored signal: do not carry on as if nothing happened
    os._exit(70)


def run_synthetic_child(link: ChildLink, options: dict[str, Any]) -> None:
    """Child target: stream scene poses over the pipe like the libsurvive child does.

    Its device clock starts at 0 with the child (as libsurvive's run time does); scene time
    runs from `t0_ns` on the host's monotonic clock, so it continues across restarts. Commands:
    ("crash", "SIGSEGV" | "SIGKILL" | ... | "abort"), ("lose", role, seconds, mode).
    """
    gen = PoseGenerator(
        Scene(SceneConfig(**options.get("scene", {}))),
        options["serials"],
        options.get("noise_position_m", 1e-4),
        options.get("noise_rotation_rad", math.radians(0.01)),
        options.get("seed", 0),
    )
    period = 1e9 / options.get("rate_hz", 250.0)
    t0, started = options["t0_ns"], monotonic_ns()
    k = max(0, math.ceil((started - t0) / period))
    writer = PoseFileWriter(options["log_path"]) if options.get("log_path") else None
    link.hello(clock="synthetic", objects=",".join(gen.serials.values()))
    while not link.stopping:
        for cmd in link.commands():
            if cmd[0] == "crash":
                _crash(cmd[1])
            elif cmd[0] == "lose":
                gen.lose(cmd[1], round(k * period), cmd[2], cmd[3])
        batch = []
        while t0 + k * period <= monotonic_ns():
            for role, p, q, tracking in gen.poses(round(k * period)):
                dev = round(t0 + k * period) - started
                batch.append((gen.serials[role], dev, *p.tolist(), *q.tolist(), tracking))
            k += 1
        if writer is not None and batch:
            for rec in batch:
                writer.write(rec[1], rec[0], rec[2:5], rec[5:9], rec[9])
            writer.flush()  # the log must hold everything sent before a crash
        link.poses(batch)
        time.sleep(max(0.0, (t0 + k * period - monotonic_ns()) / 1e9))
    if writer is not None:
        writer.close()


class SyntheticChildTrackerSource(ChildTrackerSource):
    """Scene poses from an emulated libsurvive child over the real pipe, crashable on demand."""

    def __init__(
        self,
        scene_config: SceneConfig | None = None,
        rate_hz: float = 250.0,
        serials: dict[str, str] | None = None,
        config: TrackerConfig | None = None,
        log_path: str | Path | None = None,
        seed: int = 0,
        backoff_s: tuple[float, float] = (0.2, 5.0),
        scene_t0_ns: int | None = None,
    ) -> None:
        self.scene_t0_ns = scene_t0_ns  # host monotonic ns of scene time 0; None: at start
        serials = serials or dict(DEFAULT_SERIALS)
        config = config or TrackerConfig({s: r for r, s in serials.items()}, backend="emulated")
        options = {
            "scene": asdict(scene_config or SceneConfig()),
            "rate_hz": rate_hz,
            "serials": serials,
            "seed": seed,
            "log_path": str(log_path) if log_path else None,
        }
        super().__init__(config, SYNTHETIC_CHILD_TARGET, options, backoff_s=backoff_s)

    def start(self, sink: SampleSink) -> None:
        """Start the emulated child; scene time 0 is `scene_t0_ns`, or now."""
        self._options["t0_ns"] = monotonic_ns() if self.scene_t0_ns is None else self.scene_t0_ns
        super().start(sink)

    def crash_child(self, how: str = "SIGSEGV") -> bool:
        """Make the child kill itself with signal `how` (or "abort")."""
        return self.send_command("crash", how)

    def lose_tracking(self, role: str, seconds: float, mode: str = "silent") -> bool:
        """Make the child lose tracking of `role` for `seconds`."""
        return self.send_command("lose", role, seconds, mode)
