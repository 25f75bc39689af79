"""Soak: the whole simulated rig at full rates for M minutes, with random faults.

    python tools/bench/soak.py --minutes 10 [--episode-s 60] [--seed 0] [--out DIR]

FSR 1 kHz, exo 500 Hz (slcan adapter on a pty), wrist camera 1280x800 @ 60 fps (a pre-rendered
MJPG loop), trackers 250 Hz, the retargeted hand (`--no-retarget` leaves it out), recorded as
back-to-back episodes. During each episode, every few seconds one fault from issue 9's list is
injected through the emulators: the FSR cable pulled for 2 s; 1% FSR byte corruption for 1 s, a
garbage burst and a half frame; an exo node silent for 1 s, mangled adapter frames, a PDO sent
twice; a 1 s camera stall, truncated JPEGs; the wrist tracker's tracking lost for 2 s, the
tracker child SIGKILLed; and (once per episode) both cores busy for 10 s. (Disk full and
signals end an episode: they have their own tests.)

Afterwards every file is checked against the emulators' own logs of what they sent (the FSR
board's frame log, the exo nodes' answer log, the camera's frame log, the tracker child's pose
file). Per stream it prints sent / recorded / lost in fault windows (the fault's own time, from
0.5 s before to 3 s after, for reconnects and restarts) / lost otherwise, and how many of the
lost samples the recorder reported in a fault window of its own. Lost otherwise must be 0; the
exit code is 1 if it is not.
"""

from __future__ import annotations

import argparse
import csv
import random
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from uvta.archive.reader import open_episode
from uvta.archive.topics import CAMERA_IMAGE, EXO, FSR, tracker_pose_topic
from uvta.capture.recorder import Recorder
from uvta.capture.setup import RigSession
from uvta.capture.summary import EpisodeSummary
from uvta.sim.camera_emulator import prerender_loop
from uvta.sim.rig import SimOptions, open_sim

FSR_CODES = (  # what became of a frame, as the board's log says
    "fsr frame (delivered)", "fsr frame (corrupted)", "fsr frame (corrupted delimiter)",
    "fsr frame (dropped)", "fsr frame (board FIFO full)", "fsr frame (unplugged)",
)  # fmt: skip
S, MS = 1_000_000_000, 1_000_000
STREAMS = ("fsr", "exo", "camera/wrist", "tracker/reference", "tracker/wrist")
BEFORE_NS, AFTER_NS = 500 * MS, 3 * S  # a fault window: its own time widened by these


@dataclass
class Fault:
    """One injected fault: which streams it may cost, from when to when (monotonic ns)."""

    name: str
    streams: tuple[str, ...]
    start: int
    end: int


@dataclass
class Episode:
    path: Path
    start: int  # monotonic ns
    stop: int
    summary: EpisodeSummary
    faults: list[Fault]
    pose_bytes: tuple[int, int]  # the tracker pose file's size at start and stop
    stop_called: int = 0  # when stopping began (monotonic ns)


@dataclass
class Count:
    sent: int = 0
    recorded: int = 0
    in_fault: int = 0
    otherwise: int = 0
    reported: int = 0
    examples: list[str] = field(default_factory=list)


class Injector:
    """Random faults through the emulators of one simulated rig."""

    def __init__(self, session: RigSession, rng: random.Random) -> None:
        self.sim = session.sim
        self.tracker = next(d for d in session.devices if d.stream == "tracker")
        self.rng = rng
        self.load: list[subprocess.Popen] = []
        self.load_until = 0

    def inject(self, allow_load: bool) -> Fault:
        now = time.monotonic_ns()
        kinds = ["fsr_unplug", "fsr_noise", "exo_silence", "exo_frames", "camera_stall",
                 "camera_truncate", "tracker_loss", "tracker_crash"]  # fmt: skip
        if allow_load:
            kinds.append("host_load")
        kind = self.rng.choice(kinds)
        sim = self.sim
        if kind == "fsr_unplug":
            start = sim.fsr.unplug(2.0)
            return Fault(kind, ("fsr",), start, start + 2 * S)
        if kind == "fsr_noise":
            sim.fsr.corrupt(0.01)
            time.sleep(1.0)
            sim.fsr.corrupt(0.0)
            sim.fsr.garbage(self.rng.randint(100, 3000))
            sim.fsr.half_frame()
            return Fault(kind, ("fsr",), now, time.monotonic_ns())
        if kind == "exo_silence":
            sim.exo.silence(self.rng.randint(1, 6), 1.0)
            return Fault(kind, ("exo",), now, now + S)
        if kind == "exo_frames":
            sim.exo.garble(self.rng.randint(1, 5))
            sim.exo.duplicate_next(self.rng.randint(1, 6))
            return Fault(kind, ("exo",), now, now)
        if kind == "camera_stall":
            sim.camera.inject_stall(1.0)
            return Fault(kind, ("camera/wrist",), now, now + S)
        if kind == "camera_truncate":
            sim.camera.inject_truncation(self.rng.randint(1, 3))
            return Fault(kind, ("camera/wrist",), now, now)
        if kind == "tracker_loss":
            self.tracker.lose_tracking("wrist", 2.0)
            return Fault(kind, ("tracker/wrist",), now, now + 2 * S)
        if kind == "tracker_crash":
            self.tracker.crash_child("SIGKILL")
            return Fault(kind, ("tracker/reference", "tracker/wrist"), now, now + 2 * S)
        code = "import time\nend = time.monotonic() + 10\nwhile time.monotonic() < end: pass"
        self.load = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(2)]
        return Fault(kind, STREAMS, now, now + 10 * S)

    def close(self) -> None:
        for p in self.load:
            p.kill()
            p.wait()


def record(args: argparse.Namespace, out: Path) -> tuple[list[Episode], dict, int, int]:
    avi = out / "camera-loop.avi"
    n = prerender_loop(avi, 2.0, 1280, 800, 60)
    print(f"pre-rendered {n} frames 1280x800", flush=True)
    options = SimOptions(
        seed=args.seed, fsr_rate_hz=1000, exo_rate_hz=500, tracker_rate_hz=250,
        camera=str(avi), camera_fps=60,
    )  # fmt: skip
    session = open_sim(options)
    sim = session.sim
    assert sim is not None
    rec: Recorder = session.recorder(session.calibration, retarget=args.retarget)
    rng = random.Random(args.seed)
    injector = Injector(session, rng)
    episodes: list[Episode] = []
    end = time.monotonic() + args.minutes * 60
    try:
        rec.start()
        print(f"rig started: {session.describe()}; warm-up {args.warmup:.0f} s", flush=True)
        time.sleep(args.warmup)
        k = 0
        while time.monotonic() < end - 10:
            k += 1
            length = min(args.episode_s, end - time.monotonic())
            path = out / f"soak-{k:03d}.mcap"
            meta = session.metadata(
                task="soak", episode_id=path.stem, operator="soak", glove="none",
                started=time.strftime("%Y-%m-%dT%H:%M:%S"), calibration=session.calibration,
            )  # fmt: skip
            pose0 = sim.tracker_log.stat().st_size
            start = time.monotonic_ns()
            rec.start_episode(path, meta, session.attachments())
            faults: list[Fault] = []
            loaded = False
            t_end = start + int(length * S)
            next_at = start + int(rng.uniform(3, 6) * S)
            while time.monotonic_ns() < t_end - 4 * S:
                time.sleep(max(0.0, (next_at - time.monotonic_ns()) / S))
                if time.monotonic_ns() >= t_end - 4 * S:
                    break
                room = t_end - time.monotonic_ns() > 14 * S
                f = injector.inject(allow_load=room and not loaded)
                loaded |= f.name == "host_load"
                faults.append(f)
                next_at = max(f.end, time.monotonic_ns()) + int(rng.uniform(2.5, 5) * S)
            time.sleep(max(0.0, (t_end - time.monotonic_ns()) / S))
            injector.close()
            stop_called = time.monotonic_ns()
            summary = rec.stop_episode()
            stop = time.monotonic_ns()
            pose1 = sim.tracker_log.stat().st_size
            episodes.append(
                Episode(path, start, stop, summary, faults, (pose0, pose1), stop_called)
            )
            names = ", ".join(f.name for f in faults)
            size = f"{(stop - start) / S:.0f} s, {summary.file_bytes / 1e6:.0f} MB"
            print(f"episode {k}: {size}, {len(summary.faults)} fault windows; injected: {names}",
                  flush=True)  # fmt: skip
        logs = {"fsr": sim.fsr.sent(), "exo": sim.exo.log(), "camera": list(sim.camera.log)}
        rec.close()
        logs["poses"] = sim.tracker_log.read_bytes()
    finally:
        injector.close()
        rec.close()
        session.close()
    return episodes, logs, rec.epoch_offset_ns, sim.scene_t0_ns


def unwrap(values: np.ndarray, bits: int) -> np.ndarray:
    v = values.astype(np.int64)
    return v + (np.concatenate([[0], np.cumsum(np.diff(v) < 0)]) << bits)


def classify(
    c: Count, stream: str, lost_t: np.ndarray, ep: Episode, offset: int, what: object
) -> None:
    """Sort lost samples (true times, monotonic ns) into fault windows or otherwise; `what`
    names each (one string, or one per sample)."""
    faults = [f for f in ep.faults if stream in f.streams]
    reported = [w for w in ep.summary.faults if w.stream == stream and w.kind == "samples"]
    names = [what] * len(lost_t) if isinstance(what, str) else list(what)  # type: ignore[call-overload]
    for t, what in zip(lost_t.tolist(), names, strict=True):
        if any(f.start - BEFORE_NS <= t <= f.end + AFTER_NS for f in faults):
            c.in_fault += 1
        else:
            c.otherwise += 1
            if len(c.examples) < 8:
                c.examples.append(f"{ep.path.name} +{(t - ep.start) / S:.2f} s {what}")
        e = t + offset
        if any(w.start_ns - 100 * MS <= e <= w.end_ns + 100 * MS for w in reported):
            c.reported += 1


def span(ep: Episode, t_rec: np.ndarray, name: str) -> tuple[int, int]:
    """(first, last) true time of a stream's recorded samples; says so when they stop short of
    the episode's ends by more than 2 s (the stop call, not its return: a writer behind under
    load takes a while to finish)."""
    if not len(t_rec):
        print(f"  {ep.path.name}: no {name} recorded")
        return ep.start, ep.stop_called
    lo, hi = int(t_rec.min()), int(t_rec.max())
    if lo > ep.start + 2 * S or hi < ep.stop_called - 2 * S:
        length = (ep.stop_called - ep.start) / S
        print(f"  {ep.path.name}: {name} recorded only from +{(lo - ep.start) / S:.1f} s "
              f"to +{(hi - ep.start) / S:.1f} s of {length:.1f} s")  # fmt: skip
    return lo, hi


def check(episodes: list[Episode], logs: dict, offset: int, scene_t0: int) -> dict[str, Count]:
    counts = {s: Count() for s in STREAMS}
    sent = logs["fsr"]
    fsr_seq, fsr_t = unwrap(sent["seq"], 16), sent["true_ns"]
    exo = logs["exo"]
    exo_t = (scene_t0 / S + exo.t) * S
    cam = logs["camera"]
    cam_t = np.array([f.capture_ns for f in cam], dtype=np.int64)
    for ep in episodes:
        rows = defaultdict(list)
        for m in open_episode(ep.path).messages(
            [FSR, EXO, CAMERA_IMAGE, tracker_pose_topic("reference"), tracker_pose_topic("wrist")]
        ):
            rows[m.topic].append(m)

        # What belongs to this episode: what was sent between the first and the last sample
        # of the stream in its file (which must be near the episode's ends).

        # FSR: every frame the board generated (whatever became of it)
        got = np.array([m.message.seq for m in rows[FSR]], dtype=np.int64)
        lo, hi = span(ep, fsr_t[np.isin(fsr_seq, got)], "fsr")
        inside = (fsr_t >= lo) & (fsr_t <= hi)
        c = counts["fsr"]
        c.sent += int(inside.sum())
        rec = np.isin(fsr_seq[inside], got)
        c.recorded += int(rec.sum())
        codes = sent["code"][inside][~rec]
        classify(c, "fsr", fsr_t[inside][~rec], ep, offset, [FSR_CODES[k] for k in codes])
        # exo: every SYNC period all six nodes answered
        got = np.array([m.message.seq for m in rows[EXO]], dtype=np.int64)
        lo, hi = span(ep, exo_t[np.isin(exo.index, got)], "exo")
        inside = (exo_t >= lo) & (exo_t <= hi) & exo.complete()
        c = counts["exo"]
        c.sent += int(inside.sum())
        rec = np.isin(exo.index[inside], got)
        c.recorded += int(rec.sum())
        classify(c, "exo", exo_t[inside][~rec].astype(np.int64), ep, offset, "exo period")
        # camera: every frame the sensor captured (delivered or overrun)
        got = np.array([m.publish_time_ns - offset for m in rows[CAMERA_IMAGE]], dtype=np.int64)
        lo, hi = span(ep, got, "camera")
        inside = (cam_t >= lo) & (cam_t <= hi)
        c = counts["camera/wrist"]
        c.sent += int(inside.sum())
        rec = np.isin(cam_t[inside], got)
        c.recorded += int(rec.sum())
        kinds = [f"camera frame ({cam[i].fault or 'delivered'})"
                 for i in np.flatnonzero(inside)[~rec]]  # fmt: skip
        classify(c, "camera/wrist", cam_t[inside][~rec], ep, offset, kinds)
        # trackers: the child's pose file rows written during the episode, matched in order
        segment = _pose_rows(logs["poses"], ep.pose_bytes)
        for role in ("reference", "wrist"):
            msgs = rows[tracker_pose_topic(role)]
            keys = [(m.message.pose.position.x, m.message.pose.position.y,
                     m.message.pose.position.z) for m in msgs]  # fmt: skip
            times = [m.publish_time_ns - offset for m in msgs]
            _match_poses(counts[f"tracker/{role}"], f"tracker/{role}", segment, keys, times,
                         ep, offset)  # fmt: skip
    return counts


def _pose_rows(raw: bytes, span: tuple[int, int]) -> list[tuple[str, tuple]]:
    """(serial, position) of the pose file rows written between two file sizes."""
    a, b = span
    start = raw.rfind(b"\n", 0, a) + 1
    out = []
    for r in csv.reader(raw[start:b].decode().splitlines()):
        if len(r) == 10 and r[0] != "t_ns":
            out.append((r[1], (float(r[2]), float(r[3]), float(r[4]))))
    return out


def _match_poses(
    c: Count, stream: str, segment: list, keys: list, times: list, ep: Episode, offset: int
) -> None:
    """The file's poses in order against the pose file's: a pose file row between the first
    and the last recorded that is not in the file is lost (at its predecessor's time)."""
    if not keys:
        return
    by_pos = {k: i for i, k in enumerate(keys)}
    serial = next((s for s, p in segment if p in by_pos), None)
    mine = [p for s, p in segment if s == serial]
    j, first, lost_t, last_t = 0, None, [], times[0]
    for p in mine:
        if j < len(keys) and p == keys[j]:
            first = first if first is not None else j
            last_t = times[j]
            j += 1
            c.sent += 1
            c.recorded += 1
        elif first is not None and j < len(keys):
            c.sent += 1
            lost_t.append(last_t)
    classify(c, stream, np.array(lost_t, dtype=np.int64), ep, offset, "pose")


def print_table(counts: dict[str, Count]) -> None:
    print(f"\n{'stream':<20}{'sent':>10}{'recorded':>10}{'lost in fault':>15}"
          f"{'lost otherwise':>16}{'reported':>10}")  # fmt: skip
    print(f"{'':<20}{'':>10}{'':>10}{'windows':>15}{'(must be 0)':>16}{'by rec.':>10}")
    for name, c in counts.items():
        print(f"{name:<20}{c.sent:>10}{c.recorded:>10}{c.in_fault:>15}{c.otherwise:>16}"
              f"{c.reported:>10}")  # fmt: skip
    for name, c in counts.items():
        for e in c.examples:
            print(f"  lost otherwise: {name}: {e}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0, help="how long to soak (10)")
    p.add_argument("--episode-s", type=float, default=60.0, help="episode length (60)")
    p.add_argument("--warmup", type=float, default=12.0, help="clock warm-up before (12)")
    p.add_argument("--seed", type=int, default=0, help="fault schedule and scene seed")
    p.add_argument("--no-retarget", dest="retarget", action="store_false",
                   help="leave the retargeted hand out")  # fmt: skip
    p.add_argument("--out", type=Path, help="keep the episodes here (default: temp, removed)")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="uvta-soak-") as d:
        out = args.out or Path(d)
        out.mkdir(parents=True, exist_ok=True)
        episodes, logs, offset, scene_t0 = record(args, out)
        counts = check(episodes, logs, offset, scene_t0)
    injected = defaultdict(int)
    for ep in episodes:
        for f in ep.faults:
            injected[f.name] += 1
    windows = sum(len(ep.summary.faults) for ep in episodes)
    print(f"\n{len(episodes)} episodes, faults injected: "
          + ", ".join(f"{k} {v}" for k, v in sorted(injected.items()))
          + f"; {windows} fault windows reported; "
          f"{sum(ep.summary.degraded for ep in episodes)} episodes marked degraded")  # fmt: skip
    print_table(counts)
    bad = sum(c.otherwise for c in counts.values())
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
