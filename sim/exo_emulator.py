"""The exoskeleton's six CAN encoder nodes, driven by the scripted scene.

`NodeSet` is the nodes' behaviour, independent of transport: it answers a SYNC with one TPDO1
per node (the scene's joint angles through the emulator's own "true" calibration, plus seeded
+-1 count noise), sends heartbeats at 1 Hz, injects faults, and logs every answer so tests can
compare decoded values with exactly what was sent. `EncoderNodes` puts a `NodeSet` on any
python-can bus with its own thread; `uvta.sim.slcan_emulator` puts one behind an slcan adapter.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from uvta.drivers.base import Loops
from uvta.drivers.exo_codec import (
    N_JOINTS,
    NODES,
    SYNC_COUNTER_MAX,
    SYNC_ID,
    ExoCalibration,
    heartbeat_message,
    next_sync_counter,
    node_joints,
    pdo_message,
    sync_message,
)
from uvta.sim.scene import Scene, SceneConfig

#: Sends one frame; False when it could not go out (full adapter buffer, closed channel).
FrameSink = Callable[[can.Message], bool]


@dataclass
class EmulatorConfig:
    """What the emulated exoskeleton does."""

    seed: int = 0
    nodes: tuple[int, ...] = NODES
    calibration: ExoCalibration = field(default_factory=ExoCalibration)  # how it is mounted
    noise_counts: int = 1  # uniform encoder noise, +-counts
    heartbeat_hz: float = 1.0
    scene_t0: float | None = None  # time.monotonic() of scene time 0; None: emulator start


@dataclass
class EmulatorLog:
    """What the nodes sent, one row per SYNC they saw."""

    index: np.ndarray  # (N,) int64 SYNC periods since the first one seen (unwrapped counter)
    counter: np.ndarray  # (N,) int64 SYNC counter byte
    t: np.ndarray  # (N,) float64 scene time (s since emulator start) the nodes latched at
    counts: np.ndarray  # (N, 22) uint16 counts put in the TPDOs
    answered: np.ndarray  # (N, 6) bool: column n-1 is whether node n's TPDO went out

    def save(self, path: str | Path) -> None:
        """Write the log as an .npz file."""
        np.savez(path, **self.__dict__)

    @classmethod
    def load(cls, path: str | Path) -> EmulatorLog:
        """Read a log written by `save`."""
        with np.load(path) as z:
            return cls(**{k: z[k] for k in ("index", "counter", "t", "counts", "answered")})

    def complete(self) -> np.ndarray:
        """Which rows every node of `nodes` answered."""
        return self.answered.all(axis=1)


class NodeSet:
    """The encoder nodes' behaviour: SYNC in, TPDOs and heartbeats out, faults on request."""

    def __init__(self, config: EmulatorConfig | None = None) -> None:
        self.config = cfg = config or EmulatorConfig()
        self._scene = Scene(SceneConfig(seed=cfg.seed))
        self._rng = np.random.default_rng(cfg.seed + 1)
        self._lock = threading.Lock()
        self.t0 = time.monotonic() if cfg.scene_t0 is None else cfg.scene_t0
        self._silent_until: dict[int, float] = {}
        self._duplicate: set[int] = set()
        self._drop: Counter[int] = Counter()
        self._next_hb = dict.fromkeys(cfg.nodes, self.t0)
        self._last_counter: int | None = None
        self._index = -1
        self._rows: list[tuple[int, int, float, np.ndarray, np.ndarray]] = []
        self.stats: Counter[str] = Counter()

    # -- faults (any thread) -----------------------------------------------------------------

    def silence(self, node: int, seconds: float) -> None:
        """Node `node` sends nothing (no TPDO, no heartbeat) for `seconds`."""
        with self._lock:
            self._silent_until[node] = time.monotonic() + seconds

    def duplicate_next(self, node: int) -> None:
        """Node `node` sends its next TPDO twice."""
        with self._lock:
            self._duplicate.add(node)

    def drop_next(self, node: int, k: int) -> None:
        """Node `node` skips its next `k` TPDOs (and keeps its heartbeat)."""
        with self._lock:
            self._drop[node] += k

    # -- frames ------------------------------------------------------------------------------

    def answer_sync(self, counter: int, now: float, send: FrameSink) -> None:
        """Latch the scene at `now` and send each node's TPDO1 for SYNC `counter`."""
        t = now - self.t0
        noise = self._rng.integers(
            -self.config.noise_counts, self.config.noise_counts + 1, N_JOINTS
        )
        counts = self.config.calibration.counts(self._scene.joints(t))
        counts = ((counts.astype(np.int64) + noise) % 16384).astype(np.uint16)
        answered = np.zeros(len(NODES), dtype=bool)
        for node in self.config.nodes:
            with self._lock:
                if self._silent(node, now):
                    continue
                if self._drop[node]:
                    self._drop[node] -= 1
                    self.stats["dropped_pdos"] += 1
                    continue
                twice = node in self._duplicate
                self._duplicate.discard(node)
            msg = pdo_message(node, counter, [int(c) for c in counts[node_joints(node)]])
            answered[node - 1] = send(msg)
            if twice and send(msg):
                self.stats["duplicated_pdos"] += 1
        if self._last_counter is None:
            self._index = counter - 1
        else:
            self._index += (counter - self._last_counter) % SYNC_COUNTER_MAX
        self._last_counter = counter
        self._rows.append((self._index, counter, t, counts, answered))

    def send_heartbeats(self, now: float, send: FrameSink) -> float:
        """Send the heartbeats that are due; returns when the next one is (monotonic s)."""
        period = 1.0 / self.config.heartbeat_hz
        for node, due in self._next_hb.items():
            if now < due:
                continue
            with self._lock:
                silent = self._silent(node, now)
            if not silent and send(heartbeat_message(node)):
                self.stats["heartbeats"] += 1
            self._next_hb[node] = max(due + period, now)
        return min(self._next_hb.values())

    def log(self) -> EmulatorLog:
        """Everything answered so far."""
        rows = list(self._rows)
        n = len(rows)
        return EmulatorLog(
            index=np.array([r[0] for r in rows], dtype=np.int64),
            counter=np.array([r[1] for r in rows], dtype=np.int64),
            t=np.array([r[2] for r in rows], dtype=np.float64),
            counts=np.array([r[3] for r in rows], dtype=np.uint16).reshape(n, N_JOINTS),
            answered=np.array([r[4] for r in rows], dtype=bool).reshape(n, len(NODES)),
        )

    def _silent(self, node: int, now: float) -> bool:
        return now < self._silent_until.get(node, 0.0)


class SyncClock:
    """SYNC generation at a fixed rate, for adapters that send SYNC themselves."""

    def __init__(self, rate_hz: float) -> None:
        self.period = 1.0 / rate_hz
        self.due = time.monotonic()
        self.counter = 0

    def tick(self, now: float) -> int | None:
        """The next counter if a SYNC is due at `now`, else None."""
        if now < self.due:
            return None
        self.due = max(self.due + self.period, now - self.period)  # no long catch-up bursts
        self.counter = next_sync_counter(self.counter)
        return self.counter


class EncoderNodes:
    """Encoder nodes attached to a python-can bus, answering SYNC on their own thread."""

    def __init__(self, bus: can.BusABC, config: EmulatorConfig | None = None) -> None:
        self.bus = bus
        self.nodes = NodeSet(config)
        self._loops = Loops()
        self._stop = self._loops.stop_event
        self._sync: SyncClock | None = None
        self._errors: list[int] = []

    @classmethod
    def on_virtual(cls, channel: str, config: EmulatorConfig | None = None) -> EncoderNodes:
        """Nodes on their own handle of python-can's in-process `virtual` bus `channel`."""
        return cls(can.Bus(interface="virtual", channel=channel), config)

    def start(self) -> EncoderNodes:
        """Begin answering; returns self."""
        self._loops.start(("exo-emulator", self._run))
        return self

    def stop(self) -> None:
        """Stop the thread and shut the bus handle down; safe twice."""
        self._loops.stop()
        self.bus.shutdown()

    def __enter__(self) -> EncoderNodes:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def generate_sync(self, rate_hz: float | None) -> None:
        """Put SYNC on the bus at `rate_hz` ourselves (the adapter-SYNC setup); None stops."""
        self._sync = SyncClock(rate_hz) if rate_hz else None

    def send_error_frame(self, error_class: int = 0x080) -> None:
        """Put one error frame (SocketCAN CAN_ERR_* class bits as its id) on the bus."""
        self._errors.append(error_class)

    def silence(self, node: int, seconds: float) -> None:
        """See `NodeSet.silence`."""
        self.nodes.silence(node, seconds)

    def duplicate_next(self, node: int) -> None:
        """See `NodeSet.duplicate_next`."""
        self.nodes.duplicate_next(node)

    def drop_next(self, node: int, k: int) -> None:
        """See `NodeSet.drop_next`."""
        self.nodes.drop_next(node, k)

    def log(self) -> EmulatorLog:
        """See `NodeSet.log`."""
        return self.nodes.log()

    def _send(self, msg: can.Message) -> bool:
        try:
            self.bus.send(msg)
        except can.CanError:
            return False
        return True

    def _run(self) -> None:
        nodes, send = self.nodes, self._send
        next_hb = time.monotonic()
        while not self._stop.is_set():
            sync = self._sync
            wake = min(next_hb, sync.due if sync else next_hb + 1.0)
            msg = self.bus.recv(min(0.05, max(0.0, wake - time.monotonic())))
            now = time.monotonic()
            if _is_sync(msg):
                nodes.answer_sync(msg.data[0], now, send)  # type: ignore[union-attr]
            if sync is not None and (counter := sync.tick(now)) is not None:
                send(sync_message(counter))
                nodes.answer_sync(counter, now, send)
            while self._errors:
                cls = self._errors.pop(0)
                send(can.Message(arbitration_id=cls, is_error_frame=True, data=bytes(8)))
            next_hb = nodes.send_heartbeats(now, send)


def _is_sync(msg: can.Message | None) -> bool:
    return (
        msg is not None
        and msg.arbitration_id == SYNC_ID
        and bool(msg.data)
        and not msg.is_error_frame
        and not msg.is_remote_frame
    )
