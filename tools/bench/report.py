"""QA report speed: seconds per episode of `uvta-review DIR --report OUT`, against the plain
reader pass (open the episode, decode every message) over the same episodes in the same run.

    python tools/bench/report.py [--archives DIR] [--seconds 10] [--workers N]

Without --archives, a human episode (`uvta-capture --sim`, real drivers and emulators), a
robot teleoperation episode and a robot rollout episode (MuJoCo, scripted) of --seconds each
are written to a temporary folder first. Target: under 2 s per 10 s episode on 2 cores. The
CPU seconds (the report process and its workers) say what one free core would take, on a
machine whose other core is busy.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from uvta.archive.layout import find_episodes
from uvta.archive.reader import open_episode
from uvta.capture.report import write_report
from uvta.capture.report_data import episode_start_ns
from uvta.sim.milestones import score_rollout
from uvta.sim.mujoco_controller import run_scripted
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import Layout
from uvta.sim.robot_episodes import RobotSimOptions, session_metadata, write_log


def simulated_archive(root: Path, seconds: float) -> None:
    """One human, one robot teleoperation and one robot rollout episode under `root`."""
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    cmd = [
        sys.executable,
        "-m",
        "uvta.capture.cli",
        "--task",
        "liquid_transfer",
        "--sim",
        "--episodes",
        "1",
        "--duration",
        str(seconds),
        "--warmup",
        "2",
        "--out",
        str(root / "human"),
    ]
    for _ in range(3):  # a starved machine can keep an emulator from starting in time
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
        if done.returncode == 0:
            break
    else:
        sys.exit(f"uvta-capture --sim failed: {done.stderr.strip().splitlines()[-1]}")
    for name, seed in (("demonstration", 1), ("rollout", 2)):
        options = RobotSimOptions(seed=seed, duration_s=seconds)
        robot = SimRobot(options.camera_width, options.camera_height, render=True, seed=seed)
        run_scripted(robot, Layout.sample(seed), seconds)
        score = score_rollout(robot.log)
        meta = session_metadata(options, "liquid_transfer", name, "bench", "2026-12-18T10:00:00")
        record = {"milestones": ";".join(score.achieved), "score": str(float(score.score))}
        meta[f"uvta.{name}"] = record
        path = root / "robot" / f"{name}.mcap"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_log(path, robot.log, options, meta, "teleop" if name == "demonstration" else "policy")


def _cpu_s() -> float:
    """CPU seconds of this process and its finished workers: what one free core would take."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--archives", type=Path, help="an archive folder (default: simulated)")
    p.add_argument("--seconds", type=float, default=10.0, help="simulated episode length")
    p.add_argument(
        "--workers", type=int, default=None, help="episodes drawn at once (default: one per core)"
    )
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = args.archives or Path(tmp) / "archive"
        if args.archives is None:
            print(f"writing 3 simulated episodes of {args.seconds:g} s ...", file=sys.stderr)
            simulated_archive(root, args.seconds)
        paths = find_episodes(root)
        spans, read_s = [], []
        for path in paths:
            t0 = time.perf_counter()
            ep = open_episode(path)
            n = sum(1 for _ in ep.messages())
            read_s.append(time.perf_counter() - t0)
            spans.append((ep.time_range()[1] - episode_start_ns(ep)) / 1e9)
            print(
                f"  {path.name}: {spans[-1]:.1f} s, {n} messages, reader {read_s[-1]:.2f} s",
                file=sys.stderr,
            )
        t0, c0 = time.perf_counter(), _cpu_s()
        write_report(root, Path(tmp) / "report", workers=args.workers)
        report_s, cpu_s = time.perf_counter() - t0, _cpu_s() - c0
    per_ep = report_s / len(paths)
    per_10s = report_s / sum(spans) * 10
    base = sum(read_s) / len(paths)
    print(
        f"report: {per_ep:.2f} s per episode ({per_10s:.2f} s per 10 s of episode, target < 2), "
        f"reader pass alone {base:.2f} s per episode ({per_ep / base:.1f}x), "
        f"CPU {cpu_s / sum(spans) * 10:.2f} s per 10 s of episode, "
        f"{len(paths)} episodes, {os.cpu_count()} cores"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
