"""`uvta-capture`: record demonstration episodes from the rig (or the simulated rig)."""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import logging
import os
import queue
import re
import signal
import sys
import termios
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np

from uvta.archive.layout import episode_path, find_unfinished
from uvta.archive.repair import RepairError, repair_episode
from uvta.capture.live import LiveView, ViewerError, builder_for, open_live
from uvta.capture.out_lock import OutLocked, lock_out
from uvta.capture.recorder import Recorder
from uvta.capture.rig import RigFileError, load_rig
from uvta.capture.setup import RigSession, named, open_named_rig, open_rig
from uvta.capture.status import StatusLine, print_summary
from uvta.capture.summary import EpisodeSummary
from uvta.drivers.base import DeviceError
from uvta.ik.exo_retarget import ExoRetargeter
from uvta.rig_calibration import CalibrationError, RigCalibration

_TASK_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")
_MAX_SEED = 40_000  # robot scenes are seed * 100_003 + episode, below 2**32
_LOCKS: list[IO[str]] = []  # the --out locks this process holds
_MAX_DURATION_S = 3600.0  # an episode or warm-up longer than an hour is a typing mistake
_MIN_EPISODE_S = 0.5  # an episode stopped sooner holds nothing anyone meant to record
_ANSWER_S = 30.0  # a device silent this long after starting never answers (a child process
# that imports its backend on a starved machine can take many seconds before its first sample)


class UsageError(Exception):
    """A problem with the command line or its inputs; printed as one line."""


def build_parser() -> argparse.ArgumentParser:
    """The command line of uvta-capture."""
    p = argparse.ArgumentParser(
        prog="uvta-capture",
        description="Record human demonstrations from the glove rig into MCAP episodes "
        "(one file per episode, <out>/<task>/<YYYYmmdd>/<episode-id>.mcap).",
        epilog="Interactive keys: Enter starts/stops an episode, d + Enter discards the last "
        "episode, q + Enter quits. With --episodes the run is unattended.",
    )
    p.add_argument("--task", required=True, help="task name, e.g. liquid_transfer")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--sim", action="store_true", help="record from the simulated rig")
    src.add_argument("--rig", type=Path, help="rig TOML file (see README 'Rig file')")
    p.add_argument("--out", type=Path, default=Path("archive"), help="archive root (./archive)")
    p.add_argument("--episodes", type=int, help="record N episodes unattended, then quit")
    p.add_argument(
        "--duration",
        type=float,
        help="seconds per episode (20; with --robot 8, one scripted demonstration)",
    )
    p.add_argument("--operator", default=os.environ.get("USER", "unknown"), help="who records")
    p.add_argument("--glove", default="unspecified", help="glove colour/id worn")
    p.add_argument("--calibration", type=Path, help="rig calibration file (uvta-calibrate)")
    p.add_argument(
        "--require-calibration",
        action="store_true",
        help="refuse to record without a calibration file",
    )
    p.add_argument(
        "--seed", type=int, default=0, help=f"simulated demonstration seed, 0 to {_MAX_SEED} (0)"
    )
    p.add_argument(
        "--robot",
        action="store_true",
        help="with --sim: write simulated robot episodes instead of human ones: the scripted "
        "demonstrator in MuJoCo, each episode in its own scene and start pose drawn from "
        "--seed, with DART noise on the executed wrist",
    )
    p.add_argument(
        "--warmup",
        type=float,
        default=12.0,
        help="seconds the clocks learn before the first episode (12: a 100 ppm device clock "
        "shows its skew against 1 ms USB polling only after ~10 s)",
    )
    p.add_argument(
        "--live",
        action="store_true",
        help="stream to a Rerun viewer: a local one with a display, else served on 127.0.0.1 "
        "(the URL is printed)",
    )
    p.add_argument(
        "--bind",
        default="127.0.0.1",
        metavar="ADDR",
        help="with --live and no display: the address the served viewer listens on "
        "(127.0.0.1); any other is reachable by others, and the viewer has no authentication",
    )
    p.add_argument(
        "--port",
        type=int,
        metavar="N",
        help="with --live and no display: the web viewer's port (9090, or a free one)",
    )
    p.add_argument(
        "--live-url",
        metavar="URL",
        help="stream to a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy",
    )
    p.add_argument(
        "--scene-camera",
        action="store_true",
        help="with --sim: add a scene camera (camera/scene, 320x240 at 15 fps) rendered from a "
        "fixed viewpoint in front of the table",
    )
    p.add_argument("-v", "--verbose", action="store_true", help="log driver details")
    return p


def _check_args(args: argparse.Namespace) -> None:
    if not _TASK_RE.fullmatch(args.task):
        raise UsageError(
            f"--task {args.task!r}: use letters, digits, '_' and '-' (up to 64), "
            "e.g. liquid_transfer"
        )
    if not args.sim and args.rig is None:
        raise UsageError("say where to record from: --sim (simulated rig) or --rig FILE.toml")
    if not args.live and (args.bind != "127.0.0.1" or args.port is not None):
        raise UsageError("--bind and --port go with --live (the served web viewer)")
    if args.port is not None and not 0 < args.port < 65536:
        raise UsageError(f"--port {args.port}: give a TCP port, 1 to 65535")
    if args.robot and not args.sim:
        raise UsageError("--robot writes simulated robot episodes: use it with --sim")
    if args.scene_camera and (not args.sim or args.robot):
        raise UsageError("--scene-camera adds a camera to the simulated rig: use it with --sim")
    if args.episodes is not None and args.episodes < 1:
        raise UsageError(f"--episodes {args.episodes}: must be at least 1")
    if args.duration is None:  # a robot demonstration is over in 8 s; idle frames teach nothing
        args.duration = 8.0 if args.robot else 20.0
    if not 0 < args.duration <= _MAX_DURATION_S:  # also refuses nan and inf
        raise UsageError(
            f"--duration {args.duration}: give the seconds per episode, more than 0 and at "
            f"most {_MAX_DURATION_S:.0f} (one hour)"
        )
    if not 0 <= args.seed <= _MAX_SEED:
        raise UsageError(f"--seed {args.seed}: give a seed from 0 to {_MAX_SEED}")
    if not 0 <= args.warmup <= _MAX_DURATION_S:
        raise UsageError(
            f"--warmup {args.warmup}: give seconds from 0 to {_MAX_DURATION_S:.0f} (default 12)"
        )
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        probe = args.out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise UsageError(
            f"--out {args.out}: cannot write there ({e.strerror}); choose a writable folder"
        ) from None


def _load_calibration(args: argparse.Namespace, session: RigSession) -> RigCalibration | None:
    if args.calibration is not None:
        return RigCalibration.load(args.calibration)
    if session.calibration is not None:
        return session.calibration
    if args.require_calibration:
        raise UsageError("no calibration: pass --calibration FILE (made by uvta-calibrate)")
    return None


def _live_retarget() -> Callable[[np.ndarray, int], np.ndarray]:
    """Exo angles -> Sharpa joints for the live view's hand (its own solver instance)."""
    from uvta.ik import SharpaIK, load_exo

    solve = ExoRetargeter(load_exo(), SharpaIK())
    return lambda angles, capture_ns: solve(angles, capture_ns).q


def _repair_unfinished(root: Path) -> None:
    for path in find_unfinished(root):
        try:
            report = repair_episode(path)
        except (RepairError, OSError) as e:  # not ours to fix: say so, record on
            print(f"left unfinished file alone: {e}", file=sys.stderr)
            continue
        print(
            f"repaired unfinished episode {path} ({report.messages} messages kept, "
            f"{report.lost_tail_bytes} bytes of torn tail dropped; original kept as "
            f"{path.name}.unfinished)",
            file=sys.stderr,
        )


_WAKE = "\x00"  # put in `keys` when a signal stops the run: no command, it only wakes a wait


@dataclass
class _Control:
    """What the operator (or a signal) asked for."""

    keys: queue.SimpleQueue[str]
    stop: threading.Event


def stop_on_signals(stop: threading.Event, keys: queue.SimpleQueue[str]) -> None:
    """SIGINT and SIGTERM set `stop` and wake whoever waits on `keys`.

    The handler only writes a byte to a pipe; a thread of its own does the rest. A handler
    runs between any two bytecodes of the main thread, so taking a lock there (Event.set,
    a queue's put) can deadlock a main thread that holds it. And a `SimpleQueue.get(timeout)`
    that a signal interrupts near its deadline waits forever (seen on CPython 3.11: the
    timeout left after the handler is negative, which the lock takes as "none"), so the wait
    must be woken by an item, not by time.
    """
    read_fd, write_fd = os.pipe()

    def watch() -> None:
        with contextlib.suppress(OSError):
            os.read(read_fd, 1)
        stop.set()
        keys.put(_WAKE)

    threading.Thread(target=watch, name="signals", daemon=True).start()

    def on_signal(signum: int, _frame: object) -> None:
        with contextlib.suppress(OSError):
            os.write(write_fd, b"s")

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)


def _stdin_reader(ctl: _Control) -> None:
    for line in sys.stdin:
        ctl.keys.put(line.strip().lower())
    ctl.keys.put("q")  # EOF: quit


def _check_answering(session: RigSession, stop: threading.Event, started: float) -> None:
    """Every device of the rig file has sent something within `_ANSWER_S` of starting, or the
    run stops here with one line naming the silent ones (a bus with no nodes, a camera that
    never streams)."""
    while not stop.is_set():
        silent = [d for d in session.devices if d.health().received == 0]
        waited = time.monotonic() - started
        if not silent:
            return
        if waited >= _ANSWER_S:
            names = ", ".join(session.where(d.stream) for d in silent)
            what = (
                "its emulator did not start; see the log above (-v for more)"
                if session.sim is not None
                else "check that it is powered, connected and set up as the rig file says"
            )
            raise UsageError(f"{names}: no data within {waited:.0f} s of starting; {what}")
        stop.wait(0.1)


def _record_one(
    args: argparse.Namespace,
    rec: Recorder,
    session: RigSession,
    calibration: RigCalibration | None,
    until: float | None,
    ctl: _Control,
    status: StatusLine,
) -> EpisodeSummary:
    now = dt.datetime.now().astimezone()
    episode_id, path = episode_path(args.out, args.task, now)
    metadata = session.metadata(
        task=args.task,
        episode_id=episode_id,
        operator=args.operator,
        glove=args.glove,
        started=now.isoformat(timespec="milliseconds"),
        calibration=calibration,
    )
    rec.start_episode(path, metadata, session.attachments())
    print(f"recording {path}", file=sys.stderr)
    while not ctl.stop.is_set():
        if until is not None and time.monotonic() >= until:
            break
        try:
            key = ctl.keys.get(timeout=0.2)
        except queue.Empty:
            status.update(rec)
            continue
        if key in ("", "q"):
            if key == "q":
                ctl.keys.put("q")  # quit after this episode is closed
            break
    status.clear()
    return rec.stop_episode()


def run(args: argparse.Namespace) -> int:
    """Record episodes as the arguments say; returns the exit code."""
    _check_args(args)
    try:
        lock = lock_out(args.out)  # held until this process ends, however it ends
    except OutLocked as e:
        raise UsageError(str(e)) from None
    _LOCKS.append(lock)
    _repair_unfinished(args.out)
    if args.robot:
        return named("robot_episodes")(args)
    if args.sim:
        session = open_named_rig("sim", seed=args.seed, scene_camera=args.scene_camera)
    else:
        session = open_rig(load_rig(args.rig))
    calibration = _load_calibration(args, session)
    if calibration is None:
        print(
            "WARNING: no rig calibration (--calibration): episodes are marked uncalibrated; "
            "run uvta-calibrate before recording data you will train on",
            file=sys.stderr,
        )
    ctl = _Control(queue.SimpleQueue(), threading.Event())
    stop_on_signals(ctl.stop, ctl.keys)
    live: LiveView | None = None
    if args.live or args.live_url:
        try:
            live = open_live(
                args.live_url, builder_for(calibration), session.devices,
                retarget=_live_retarget(), bind=args.bind, port=args.port,
            )  # fmt: skip
        except BaseException:
            session.close()
            raise
    rec = session.recorder(calibration, on_sample=live.on_sample if live else None)
    status = StatusLine(sys.stderr)
    summaries: list[EpisodeSummary] = []
    try:
        rec.start()
        started = time.monotonic()
        print(f"rig started: {session.describe()}", file=sys.stderr)
        if args.warmup > 0:
            print(f"learning device clocks for {args.warmup:g} s...", file=sys.stderr)
        ctl.stop.wait(args.warmup)  # let the clock estimators see a few bins first
        # every stream is flowing before the first episode starts: an episode begun sooner
        # would miss a device (the simulated rig's emulators too: on a loaded machine their
        # child processes can take seconds to send a first sample)
        _check_answering(session, ctl.stop, started)
        if args.episodes is not None:
            for _ in range(args.episodes):
                if session.sim is not None:  # start just before a scripted cycle
                    session.sim.wait_for_cycle(ctl.stop)
                if ctl.stop.is_set():
                    break
                until = time.monotonic() + args.duration
                _keep(_record_one(args, rec, session, calibration, until, ctl, status), summaries)
        else:
            _drop_typed_ahead()
            threading.Thread(target=_stdin_reader, args=(ctl,), daemon=True).start()
            print("Enter: start/stop episode, d: discard last, q: quit", file=sys.stderr)
            while not ctl.stop.is_set():
                try:
                    key = ctl.keys.get(timeout=0.2)
                except queue.Empty:
                    status.update(rec)
                    continue
                if key == "q":
                    break
                if key == "d":
                    _discard(summaries)
                elif key == "":
                    _keep(
                        _record_one(args, rec, session, calibration, None, ctl, status), summaries
                    )
    finally:
        last = rec.close()
        if last is not None:
            _keep(last, summaries)
        if live is not None:
            live.close()
        session.close()
    failed = [s for s in summaries if s.write_error]
    return 1 if failed else 0


def _drop_typed_ahead() -> None:
    """Forget keys typed before the prompt (an Enter pressed while the rig started)."""
    with contextlib.suppress(OSError, termios.error, ValueError):
        if sys.stdin.isatty():
            termios.tcflush(sys.stdin.fileno(), termios.TCIFLUSH)


def _keep(summary: EpisodeSummary, summaries: list[EpisodeSummary]) -> None:
    """Print a finished episode's table; one stopped before it recorded anything (Enter
    twice, stdin at its end) is removed instead of left on disk as an empty file."""
    if summary.duration_s < _MIN_EPISODE_S and not summary.write_error:
        with contextlib.suppress(FileNotFoundError):
            summary.path.unlink()
        print(
            f"episode {summary.path} removed: it stopped after {summary.duration_s:.1f} s, "
            "before anything was recorded",
            file=sys.stderr,
        )
        return
    summaries.append(summary)
    print_summary(summary, sys.stdout)


def _discard(summaries: list[EpisodeSummary]) -> None:
    if not summaries:
        print("nothing to discard", file=sys.stderr)
        return
    s = summaries.pop()
    target = s.path.with_name(s.path.name + ".discarded")
    os.replace(s.path, target)
    print(f"discarded {s.path} (kept as {target.name})", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Entry point of uvta-capture."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return run(args)
    except (UsageError, RigFileError, CalibrationError, DeviceError, ViewerError) as e:
        print(f"uvta-capture: {e}", file=sys.stderr)
        return 2
    finally:
        while _LOCKS:
            _LOCKS.pop().close()  # the --out lock: the next capture may record there


__all__ = ["build_parser", "main", "run"]

if __name__ == "__main__":
    sys.exit(main())
