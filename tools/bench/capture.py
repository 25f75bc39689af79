"""Recorder benchmark: the whole simulated rig at full rates into one episode.

    python tools/bench/capture.py [--seconds 60] [--warmup 120] [--camera loop|live|both]
                                  [--out DIR]

FSR 1 kHz, exo 500 Hz, trackers 250 Hz, each device behind its real channel, and the wrist
camera in one of two modes: `loop`, 1280x800 @ 60 fps from a pre-rendered MJPG loop played
through the video-file source (the renderer is too slow for 60 fps), or `live`, the simulated
rig's defaults (`uvta-capture --sim`: the fisheye renderer at 640x480 @ 30 fps in its own
process). `both` (the default) runs one after the other and ends with their losses side by
side. After `--warmup` seconds of clock learning (by default the
estimator's fit window; `--warmup 15` shows a first episode right after a cold start) one
episode is recorded for `--seconds`, then per stream it prints expected / recorded / lost
(against the emulators' own logs), the capture-time error p50/p99 of the estimator next to
arrival-time stamping measured in the same run, the recorder's CPU (writer thread and each driver's
threads, % of one core) and the file rate in MB/min. `--out DIR` keeps the episode, the
emulators' logs (fsr-sent.npy, exo-log.npz, tracker-poses.csv) and the file clock's offset
(epoch-offset-ns.txt) for a closer look.

Targets: 0 lost; estimator p99 <= 0.1 ms on an idle machine; at least 20x better than
arrival stamping; recorder (writer thread) under 50% of one core.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uvta.archive.reader import open_episode
from uvta.archive.topics import (
    CAMERA_IMAGE,
    EXO,
    FSR,
    tracker_pose_topic,
    tracker_raw_topic,
)
from uvta.capture.clock import ClockConfig
from uvta.drivers.tracker_replay import read_pose_file
from uvta.sim.camera_emulator import prerender_loop
from uvta.sim.fsr_emulator import DELIVERED
from uvta.sim.rig import SimOptions, open_sim
from uvta.sim.scene import Scene, SceneConfig

_NS = 1_000_000_000
_WARMUP_S = ClockConfig().window_s


@dataclass
class Row:
    """One stream's line of the table."""

    name: str
    expected: int
    recorded: int
    est_us: np.ndarray | None = None  # |estimated - true| capture time, us
    arr_us: np.ndarray | None = None  # |arrival - true|, us

    @property
    def lost(self) -> int:
        return self.expected - self.recorded


def read_messages(path: Path) -> dict[str, list[tuple[int, int, object]]]:
    """(log_time, publish_time, message) per topic, in log-time order."""
    out: dict[str, list[tuple[int, int, object]]] = {}
    for m in open_episode(path).messages():
        out.setdefault(m.topic, []).append((m.log_time_ns, m.publish_time_ns, m.message))
    return out


def _unwrap(values: np.ndarray, bits: int) -> np.ndarray:
    v = values.astype(np.int64)
    return v + (np.concatenate([[0], np.cumsum(np.diff(v) < 0)]) << bits)


def _times(rows: list[tuple[int, int, object]], offset: int) -> tuple[np.ndarray, np.ndarray]:
    log = np.array([r[0] for r in rows], dtype=np.int64) - offset
    pub = np.array([r[1] for r in rows], dtype=np.int64) - offset
    return log, pub


def fsr_row(rows: list, sent: np.ndarray, offset: int) -> Row:
    """FSR: the board's log has the true sample time of every frame."""
    seq = np.array([m.seq for _, _, m in rows], dtype=np.int64)
    log_seq = _unwrap(sent["seq"], 16)
    window = (log_seq >= seq.min()) & (log_seq <= seq.max())
    index = {int(s): i for i, s in enumerate(log_seq)}
    true = sent["true_ns"][[index[int(s)] for s in seq]]
    arrival, est = _times(rows, offset)
    delivered = int((sent["code"][window] == DELIVERED).sum())
    row = Row("fsr", int(window.sum()), len(rows), np.abs(est - true) / 1e3)
    row.arr_us = np.abs(arrival - true) / 1e3
    if delivered != row.expected:
        row.name = f"fsr ({row.expected - delivered} lost on the wire)"
    return row


def exo_row(rows: list, log, scene_t0_ns: int, offset: int) -> Row:
    """Exo: the nodes log the scene time they latched each SYNC at."""
    seq = np.array([m.seq for _, _, m in rows], dtype=np.int64)
    index = {int(s): i for i, s in enumerate(log.index)}
    true = np.array([round(log.t[index[int(s)]] * 1e9) + scene_t0_ns for s in seq])
    arrival, est = _times(rows, offset)
    row = Row("exo", int(seq.max() - seq.min() + 1), len(rows), np.abs(est - true) / 1e3)
    row.arr_us = np.abs(arrival - true) / 1e3
    return row


def camera_row(rows: list, frame_log: list, offset: int) -> Row:
    """Camera: the source logs each frame's capture time, delivered or lost."""
    arrival, est = _times(rows, offset)
    capture = np.array([f.capture_ns for f in frame_log], dtype=np.int64)
    window = (capture >= est.min()) & (capture <= est.max())
    logged = np.isin(est, capture)
    true = est[logged]  # the buffer timestamp is the logged capture time, exactly, or absent
    row = Row("camera/wrist", int(window.sum()), len(rows), np.abs(est[logged] - true) / 1e3)
    row.arr_us = np.abs(arrival[logged] - true) / 1e3
    if not logged.all():
        row.name += f" ({(~logged).sum()} frames not in the log)"
    return row


def tracker_origin(msgs: dict, scene_t0_ns: int, rate_hz: float, offset: int) -> int | None:
    """Host time at the child's device time 0. Its poses sit on the scene's tick grid, so
    true = scene_t0 + k ticks for whole k: the k under which the logged wrist poses match the
    scene best (the reference tracker stands still, so the wrist decides for both)."""
    rows = msgs.get(tracker_raw_topic("wrist"), [])
    poses = [m.pose.position for _, _, m in msgs.get(tracker_pose_topic("wrist"), [])]
    if not rows or len(poses) != len(rows):
        return None
    period = _NS / rate_hz
    dev = np.array([m.device_time_ns for _, _, m in rows], dtype=np.int64)
    est = np.array([pub for _, pub, _ in rows], dtype=np.int64) - offset
    k0 = round((np.median(est - dev) + dev[0] - scene_t0_ns) / period)
    probe = np.linspace(0, len(rows) - 1, 40).astype(int)
    xyz = np.array([[p.x, p.y, p.z] for p in poses])[probe]
    scene = Scene(SceneConfig())

    def misfit(k: int) -> float:
        t = (k * period + dev[probe] - dev[0]) / _NS
        truth = np.array([scene.tracker_pose("wrist", x)[:3, 3] for x in t])
        return float(np.linalg.norm(truth - xyz, axis=1).mean())

    k = min(range(k0 - 5, k0 + 6), key=misfit)
    return round(scene_t0_ns + k * period) - int(dev[0])


def tracker_rows(msgs: dict, pose_log: Path, scene_t0_ns: int, rate_hz: float, offset: int):
    """Trackers: poses against the child's log, times against the scene's tick grid."""
    records = read_pose_file(pose_log)
    origin = tracker_origin(msgs, scene_t0_ns, rate_hz, offset)
    out = []
    for role in ("reference", "wrist"):
        rows = msgs.get(tracker_raw_topic(role), [])
        if not rows:
            continue
        serial = rows[0][2].serial
        dev = np.array([m.device_time_ns for _, _, m in rows], dtype=np.int64)
        arrival, est = _times(rows, offset)
        t_log = records.t_ns[np.array([s == serial for s in records.serial])]
        expected = int(((t_log >= dev.min()) & (t_log <= dev.max())).sum())
        row = Row(f"tracker/{role}", expected, len(rows))
        if origin is not None:
            row.est_us = np.abs(est - (dev + origin)) / 1e3
            row.arr_us = np.abs(arrival - (dev + origin)) / 1e3
        out.append(row)
    return out


def _pct(x: np.ndarray | None, q: float) -> str:
    return "-" if x is None or not len(x) else f"{np.percentile(x, q):9.1f}"


def _gain(r: Row, q: float) -> str:
    """How many times smaller the estimator's error is than arrival stamping's."""
    if r.est_us is None or r.arr_us is None or not len(r.est_us):
        return "-"
    e, a = np.percentile(r.est_us, q), np.percentile(r.arr_us, q)
    return f"{a / e:7.1f}x" if e > 0 else "  exact"


def print_table(rows: list[Row], out=sys.stdout) -> None:
    """The per-stream table, with the estimator's gain over arrival stamping."""
    head = f"{'stream':<34}{'expected':>9}{'recorded':>9}{'lost':>6}"
    head += f"{'est p50':>10}{'est p99':>10}{'arr p50':>10}{'arr p99':>10}"
    head += f"{'gain p50':>9}{'gain p99':>9}"
    print(head + "   (errors in us)", file=out)
    for r in rows:
        line = f"{r.name:<34}{r.expected:>9}{r.recorded:>9}{r.lost:>6}"
        line += f"{_pct(r.est_us, 50):>10}{_pct(r.est_us, 99):>10}"
        line += f"{_pct(r.arr_us, 50):>10}{_pct(r.arr_us, 99):>10}"
        line += f"{_gain(r, 50):>9}{_gain(r, 99):>9}"
        print(line, file=out)


def print_targets(rows: list[Row], writer_share: float, out=sys.stdout) -> None:
    """The issue's targets, met or not (estimator targets on the FSR, the clocked stream)."""
    fsr = next(r for r in rows if r.name.startswith("fsr"))
    assert fsr.est_us is not None and fsr.arr_us is not None
    e99, a99 = np.percentile(fsr.est_us, 99), np.percentile(fsr.arr_us, 99)
    checks = [
        ("0 lost (all streams)", sum(r.lost for r in rows) == 0),
        (f"FSR estimator p99 {e99:.0f} us <= 100 us (idle machine)", e99 <= 100),
        (f"FSR estimator p99 {a99 / e99:.0f}x better than arrival >= 20x", a99 / e99 >= 20),
        (f"recorder writer {100 * writer_share:.0f}% < 50% of one core", writer_share < 0.5),
    ]
    print("\ntargets:", file=out)
    for text, ok in checks:
        print(f"  [{'ok' if ok else 'MISSED'}] {text}", file=out)


@dataclass
class Result:
    """One mode's outcome, for the side-by-side lines."""

    mode: str
    lost: dict[str, int]
    degraded: bool
    recorder_cpu: float  # whole recorder process, % of one core


def sim_options(mode: str, out_dir: Path) -> SimOptions:
    """The simulated rig of one camera mode (`loop` pre-renders its video into out_dir)."""
    if mode == "live":
        return SimOptions()  # what `uvta-capture --sim` records
    avi = out_dir / "camera-loop.avi"
    t = time.monotonic()
    n = prerender_loop(avi, 2.0, 1280, 800, 60)
    print(f"pre-rendered {n} frames 1280x800 in {time.monotonic() - t:.1f} s", flush=True)
    return SimOptions(
        fsr_rate_hz=1000, exo_rate_hz=500, tracker_rate_hz=250, camera=str(avi), camera_fps=60
    )


def run(seconds: float, warmup: float, out_dir: Path, mode: str = "loop") -> Result:
    """Record one episode from the full-rate simulated rig and print the table."""
    print(f"\n== camera {mode} ==", flush=True)
    options = sim_options(mode, out_dir)
    session = open_sim(options)
    sim = session.sim
    assert sim is not None
    rec = session.recorder(session.calibration)
    path = out_dir / "bench" / "episode.mcap"
    try:
        rec.start()
        print(f"rig started: {session.describe()}; clock warm-up {warmup:.0f} s", flush=True)
        time.sleep(warmup)
        meta = session.metadata(
            task="bench", episode_id="bench", operator="bench", glove="none",
            started=time.strftime("%Y-%m-%dT%H:%M:%S"), calibration=session.calibration,
        )  # fmt: skip
        cpu0 = {d.stream: d.health().cpu_s for d in session.devices}
        writer0, proc0, wall0 = rec.writer_cpu_s, _process_cpu(), time.monotonic()
        rec.start_episode(path, meta)
        while (left := seconds - (time.monotonic() - wall0)) > 0:
            time.sleep(min(10.0, left))
            done = time.monotonic() - wall0
            print(f"  {done:5.0f} s  writer backlog peak {rec.backlog_peak}", flush=True)
        summary = rec.stop_episode()
        wall = time.monotonic() - wall0
        writer = rec.writer_cpu_s - writer0
        proc = _process_cpu() - proc0
        cpu = {d.stream: d.health().cpu_s - cpu0[d.stream] for d in session.devices}
        sent, exo_log, frames = sim.fsr.sent(), sim.exo.log(), list(sim.camera.log)
        pose_log = out_dir / "tracker-poses.csv"
        pose_log.write_bytes(sim.tracker_log.read_bytes())
        np.save(out_dir / "fsr-sent.npy", sent)  # kept with the episode for a closer look
        exo_log.save(out_dir / "exo-log.npz")
    finally:
        rec.close()
        session.close()
    offset = rec.epoch_offset_ns
    (out_dir / "epoch-offset-ns.txt").write_text(f"{offset}\n")  # file times -> monotonic
    msgs = read_messages(path)
    rows = [
        fsr_row(msgs[FSR], sent, offset),
        exo_row(msgs[EXO], exo_log, sim.scene_t0_ns, offset),
        camera_row(msgs[CAMERA_IMAGE], frames, offset),
        *tracker_rows(msgs, pose_log, sim.scene_t0_ns, options.tracker_rate_hz, offset),
    ]
    print(f"\nepisode {wall:.1f} s, {summary.file_bytes / 1e6:.1f} MB, "
          f"{summary.file_bytes / 1e6 / (wall / 60):.1f} MB/min, "
          f"degraded={summary.degraded} {'; '.join(summary.problems)}")  # fmt: skip
    print_table(rows)
    print_targets(rows, writer / wall)
    print(f"\nCPU, % of one core over {wall:.1f} s:")
    print(f"  recorder writer thread {100 * writer / wall:6.1f}   (target < 50)")
    for name, c in cpu.items():
        print(f"  driver {name:<16}{100 * c / wall:6.1f}")
    print(f"  whole recorder process {100 * proc / wall:6.1f}   (emulators run elsewhere)")
    print(f"  writer backlog peak {rec.backlog_peak} samples")
    lost = {r.name.split()[0]: r.lost for r in rows}
    return Result(mode, lost, summary.degraded, 100 * proc / wall)


def print_modes(results: list[Result], out=sys.stdout) -> None:
    """Each camera mode's losses per stream, side by side."""
    names = list(dict.fromkeys(n for r in results for n in r.lost))
    print("\nlost per stream by camera mode:", file=out)
    print(f"  {'mode':<6}" + "".join(f"{n:>20}" for n in names)
          + f"{'degraded':>10}{'recorder CPU %':>16}", file=out)  # fmt: skip
    for r in results:
        cells = "".join(f"{r.lost.get(n, 0):>20}" for n in names)
        print(f"  {r.mode:<6}{cells}{r.degraded!s:>10}{r.recorder_cpu:>16.0f}", file=out)


def _process_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0, help="episode length (60)")
    p.add_argument(
        "--warmup", type=float, default=_WARMUP_S,
        help=f"clock learning before the episode ({_WARMUP_S:.0f}: the estimator's fit window; "
        "the FSR board's 100 ppm skew against 1 ms USB polls shows as one slip per 10 s and "
        "the fit is best once the window holds several)",
    )  # fmt: skip
    p.add_argument(
        "--camera", choices=("loop", "live", "both"), default="both",
        help="loop: 1280x800 @ 60 fps pre-rendered; live: the renderer at the simulated "
        "rig's defaults (640x480 @ 30 fps, own process); both (default)",
    )  # fmt: skip
    p.add_argument("--out", type=Path, help="keep the episode and logs here (default: temp)")
    args = p.parse_args(argv)
    modes = ("loop", "live") if args.camera == "both" else (args.camera,)
    results = []
    for mode in modes:
        if args.out is not None:
            out = args.out / mode
            out.mkdir(parents=True, exist_ok=True)
            results.append(run(args.seconds, args.warmup, out, mode))
        else:
            with tempfile.TemporaryDirectory(prefix="uvta-bench-") as d:
                results.append(run(args.seconds, args.warmup, Path(d), mode))
    print_modes(results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
