"""The libsurvive child process: the parent's supervisor and everything the child runs.

libsurvive can crash (segfault) inside its USB and solver code, so it runs in a child process:
a fresh interpreter (`python -c "...main()"`, never a fork) joined to the parent by one
socket pair that carries pickled `multiprocessing.connection` messages. Parent side:
`ChildTrackerSource` reads pose records from the pipe on its reader thread, notices a dead
child at once (exit code or signal) and restarts it with backoff; `SurviveTrackerSource`
points it at `run_survive`. Child side: `child_main` loads the target function by module
path and hands it a `ChildLink`.

Messages child -> parent, each a tuple sent with `Connection.send`:
  ("hello", {info})                      the source is up; info names its clock and objects
  ("poses", [record, ...])               record = (serial, t_dev_ns | None, px, py, pz,
                                         qx, qy, qz, qw, tracking)
  ("error", setting, problem, fix)       a user mistake; the child then exits with code 2
Messages parent -> child: ("stop",) and target-specific commands read with
`ChildLink.commands()`.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.connection import wait as wait_ready
from pathlib import Path
from typing import Any

from uvta.drivers.base import DeviceError, SampleSink, monotonic_ns
from uvta.drivers.tracker import TrackerConfig, TrackerSource

log = logging.getLogger(__name__)

PoseRecord = tuple  # (serial, t_dev_ns, px, py, pz, qx, qy, qz, qw, tracking)

EXIT_USER_ERROR = 2
SURVIVE_TARGET = "uvta.drivers.survive_child:run_survive"


class ChildError(Exception):
    """A user mistake found in the child: reported to the parent as a DeviceError."""

    def __init__(self, setting: str, problem: str, fix: str) -> None:
        super().__init__(problem)
        self.setting = setting
        self.problem = problem
        self.fix = fix


class ChildLink:
    """The child's end of the pipe: pose batches out, commands in."""

    def __init__(self, conn: Connection) -> None:
        self._conn = conn
        self.stopping = False

    def hello(self, **info: Any) -> None:
        """Tell the parent the source is up."""
        self._send(("hello", info))

    def poses(self, records: list[PoseRecord]) -> None:
        """Send a batch of pose records."""
        if records:
            self._send(("poses", records))

    def commands(self) -> list[tuple]:
        """Commands the parent sent since the last call; ("stop",) also sets `stopping`."""
        out: list[tuple] = []
        try:
            while self._conn.poll():
                msg = self._conn.recv()
                if msg[0] == "stop":
                    self.stopping = True
                else:
                    out.append(msg)
        except (EOFError, OSError):
            self.stopping = True  # the parent is gone: nobody to deliver to
        return out

    def _send(self, msg: tuple) -> None:
        try:
            self._conn.send(msg)
        except (BrokenPipeError, OSError):
            self.stopping = True


def resolve_target(target: str) -> Any:
    """The function named by "package.module:function"."""
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def child_main(conn: Connection, target: str, options: dict[str, Any]) -> None:
    """Entry point of the child process: run `target(link, options)` until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C hits the group: the parent stops us
    sys.path[:0] = list(options.get("sys_path", []))
    link = ChildLink(conn)
    try:
        try:
            fn = resolve_target(target)
        except (ImportError, AttributeError) as exc:
            raise ChildError(
                "child target",
                f"cannot load the pose source {target!r} ({exc})",
                "check the backend's module path",
            ) from exc
        fn(link, options)
    except ChildError as exc:
        with contextlib.suppress(OSError):
            conn.send(("error", exc.setting, exc.problem, exc.fix))
        conn.close()
        sys.exit(EXIT_USER_ERROR)
    conn.close()


def main() -> None:
    """Command-line entry of the child: `FD TARGET OPTIONS_JSON`."""
    fd, target, options = int(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])
    child_main(Connection(fd), target, options)


def pysurvive_install_hint() -> str:
    """How to make `import pysurvive` work on this interpreter, in one line."""
    if sys.version_info < (3, 11):
        return "install it with `pip install pysurvive`"
    return (
        "PyPI has pysurvive wheels for CPython <= 3.10 only, but the ctypes wrapper loads here: "
        "`pip install --no-deps --only-binary=:all: --python-version 3.10 --implementation cp "
        "--target DIR pysurvive==1.1.21`, then put DIR on PYTHONPATH (or set the tracker's "
        "survive_path)"
    )


def _import_pysurvive() -> Any:
    try:
        import pysurvive  # optional: only ever imported in the child
    except (ImportError, OSError) as exc:
        raise ChildError(
            "backend=survive",
            f"pysurvive is not importable ({exc.__class__.__name__}: {exc})",
            pysurvive_install_hint(),
        ) from exc
    return pysurvive


def _text(raw: bytes | str | None) -> str:
    if raw is None:
        return ""
    return raw.decode("utf-8", "replace") if isinstance(raw, bytes) else str(raw)


#: Lighthouse poses and calibration state for libsurvive's simulator (its built-in two).
SIM_LIGHTHOUSES = Path(__file__).with_name("survive_sim_lighthouses.json")


def check_survive_args(args: list[str]) -> None:
    """Refuse arguments that crash libsurvive 1.01 at start (segfaults, not errors)."""
    for flag in ("--help", "-h", "--version"):
        if flag in args:
            raise ChildError(
                "survive args", f"libsurvive crashes on {flag} inside pysurvive",
                f"remove {flag}; run libsurvive's own survive-cli for its help",
            )  # fmt: skip
    if "--simulator" in args and not {"--init-configfile", "--configfile", "-c"} & set(args):
        # driver_simulator overwrites the lighthouse records, solver state included, when
        # the config has none, and the first OOTX then dereferences NULL.
        raise ChildError(
            "survive args", "libsurvive's simulator crashes without lighthouses in its config",
            f"add --init-configfile {SIM_LIGHTHOUSES} --configfile /dev/null",
        )  # fmt: skip


def run_survive(link: ChildLink, options: dict[str, Any]) -> None:
    """Stream libsurvive poses of every tracked object (lighthouses excluded) to the parent."""
    args = [str(a) for a in options.get("args", [])]
    check_survive_args(args)
    ps = _import_pysurvive()
    ctx = ps.SimpleContext(["uvta-tracker", *args])
    if not ctx.ptr:
        raise ChildError(
            "survive args",
            "libsurvive did not start",
            "check the survive args and USB access to the lighthouse dongles (udev rules)",
        )
    lighthouse = ps.SurviveSimpleObject_LIGHTHOUSE
    objects = [_text(ps.simple_serial_number(o.ptr)) or _text(o.Name()) for o in ctx.Objects()]
    link.hello(clock="survive run time", objects=",".join(objects))
    last_t: dict[str, float] = {}
    try:
        while not link.stopping and ctx.Running():
            link.commands()
            batch: list[PoseRecord] = []
            while (obj := ctx.NextUpdated()) is not None:
                if ps.simple_object_get_type(obj.ptr) == lighthouse:
                    continue
                pose, t = obj.Pose()
                serial = _text(ps.simple_serial_number(obj.ptr)) or _text(obj.Name())
                if t <= last_t.get(serial, 0.0):
                    continue  # not solved yet (time 0), or no new solution since the last one
                last_t[serial] = t
                p, q = pose.Pos, pose.Rot  # libsurvive quaternions are w, x, y, z
                batch.append((serial, int(t * 1e9), p[0], p[1], p[2], q[1], q[2], q[3], q[0], True))
            if batch:
                link.poses(batch)
            else:
                time.sleep(0.001)  # libsurvive solves at the IMU rate; 1 ms keeps latency low
    finally:
        ps.simple_close(ctx.ptr)


# --- parent side ---


def exit_description(exitcode: int | None) -> str:
    """'SIGSEGV' for a child killed by a signal, 'exit code N' otherwise."""
    if exitcode is None:
        return "still running"
    if exitcode < 0:
        try:
            return signal.Signals(-exitcode).name
        except ValueError:
            return f"signal {-exitcode}"
    return f"exit code {exitcode}"


@dataclass
class _Child:
    proc: subprocess.Popen
    conn: Connection
    started_ns: int
    offset_ns: int | None = None  # maps this child's device clock onto the driver's


class ChildTrackerSource(TrackerSource):
    """A tracker source whose poses come from `target` ("module:function") in a child process.

    The child is started with the "spawn" context, so it shares nothing with the recorder but
    the pipe. A child that dies is reported (health message naming its exit code or signal,
    `child_exits`) and restarted with exponential backoff by the parent's reader thread.
    """

    def __init__(
        self,
        config: TrackerConfig,
        target: str,
        options: dict[str, Any] | None = None,
        start_timeout_s: float = 30.0,
        backoff_s: tuple[float, float] = (0.2, 5.0),
    ) -> None:
        super().__init__(config)
        self._target = target
        self._options = dict(options or {})
        self._start_timeout_s = start_timeout_s
        self._backoff_s = backoff_s
        self._child: _Child | None = None
        self._send_lock = threading.Lock()
        self._last_dev: tuple[int, int] | None = None  # (device ns, arrival ns) last delivered
        self._exits = 0
        self._health.extra.update(child_starts=0, child_exits=0, child_last_exit="", child_pid=-1)

    @property
    def child_pid(self) -> int | None:
        """Process id of the running child, None between restarts."""
        child = self._child
        return child.proc.pid if child is not None else None

    join_timeout_s = 10.0  # the reader stops the child politely, then by signal

    def _open(self, sink: SampleSink) -> list[tuple[str, Callable[[], None]]]:
        """Start the child and wait for its first word; the reader loop supervises it."""
        self._activate(sink)
        child = self._spawn()
        error = self._await_first(child, monotonic_ns() + int(self._start_timeout_s * 1e9))
        if error is not None:
            self._shutdown(child)
            self._deactivate()
            raise DeviceError("tracker", error[1], error[2], error[3])
        return [(f"{self.stream}-reader", lambda: self._supervise(child))]

    def _close(self) -> None:
        self._deactivate()

    def send_command(self, *msg: Any) -> bool:
        """Send a command tuple to the running child; False when there is none."""
        child = self._child
        if child is None:
            return False
        try:
            with self._send_lock:
                child.conn.send(msg)
        except OSError:
            return False
        return True

    def _spawn(self) -> _Child:
        ours, theirs = socket.socketpair()
        fd = theirs.fileno()
        cmd = [sys.executable, "-c", "from uvta.drivers.survive_child import main; main()"]
        cmd += [str(fd), self._target, json.dumps(self._options)]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p or os.getcwd() for p in sys.path)}
        proc = subprocess.Popen(cmd, pass_fds=(fd,), env=env, stdin=subprocess.DEVNULL)
        theirs.close()  # the child holds the only other end: its death reads as EOF here
        child = _Child(proc, Connection(ours.detach()), monotonic_ns())
        self._child = child
        with self._lock:
            self._health.extra["child_starts"] = int(self._health.extra["child_starts"]) + 1
            self._health.extra["child_pid"] = proc.pid
        return child

    def _await_first(self, child: _Child, deadline_ns: int) -> tuple | None:
        """Read until the child's first message; the message if it is an error."""
        while (left := deadline_ns - monotonic_ns()) > 0:
            if wait_ready([child.conn], timeout=left / 1e9):
                try:
                    msg = child.conn.recv()
                except (EOFError, OSError):
                    return None  # died before a word: the reader thread restarts it
                if msg[0] == "error":
                    return msg
                self._handle(child, msg)
                return None
        return None

    def _supervise(self, child: _Child | None) -> None:
        failures = 0
        try:
            while not self._stop_event.is_set():
                if child is None:
                    if self._stop_event.wait(self._backoff(failures)):
                        break
                    with self._lock:
                        self._health.reconnects += 1
                    child = self._spawn()
                    continue
                alive = self._pump(child, 0.02)
                self._check_tracking(monotonic_ns())
                if not alive:
                    ran_s = (monotonic_ns() - child.started_ns) / 1e9
                    failures = 1 if ran_s > 10.0 else failures + 1
                    self._child_died(child, failures)
                    child = None
        finally:
            if child is not None:
                self._shutdown(child, drain=True)

    def _pump(self, child: _Child, timeout_s: float) -> bool:
        """Handle what the child sent; False once it is gone."""
        if not wait_ready([child.conn], timeout=timeout_s):
            return True
        for _ in range(500):  # bounded, so a flood cannot starve the loss check
            try:
                if not child.conn.poll():
                    break
                msg = child.conn.recv()
            except (EOFError, OSError):
                return False
            self._handle(child, msg)
        return True

    def _handle(self, child: _Child, msg: tuple) -> None:
        kind = msg[0]
        if kind == "poses":
            arrival = monotonic_ns()
            for serial, t_dev, px, py, pz, qx, qy, qz, qw, tracking in msg[1]:
                self._deliver(
                    serial, (px, py, pz), (qx, qy, qz, qw), tracking,
                    self._device_time(child, t_dev, arrival), arrival,
                )  # fmt: skip
        elif kind == "hello":
            with self._lock:
                for key, value in msg[1].items():
                    self._health.extra[f"child_{key}"] = value
            self._set_problem("", "")
        elif kind == "error":
            self._set_problem("failed", f"{msg[2]} ({msg[1]}); {msg[3]}")

    def _device_time(self, child: _Child, t_dev: int | None, arrival: int) -> int | None:
        """Child clock -> driver clock: a restarted child's clock continues where the last one
        stopped, advanced by the host time in between, so device time never runs backwards."""
        if t_dev is None:
            return None
        if child.offset_ns is None:
            last = self._last_dev
            child.offset_ns = 0 if last is None else last[0] + (arrival - last[1]) - t_dev
        out = t_dev + child.offset_ns
        if self._last_dev is None or out > self._last_dev[0]:
            self._last_dev = (out, arrival)
        return out

    def _child_died(self, child: _Child, failures: int) -> None:
        self._reap(child, 1.0)
        how = exit_description(child.proc.returncode)
        self._child = None
        child.conn.close()
        self._exits += 1
        delay = self._backoff(failures)
        log.warning("tracker child process died (%s); restarting in %.1f s", how, delay)
        with self._lock:
            self._health.extra.update(child_exits=self._exits, child_last_exit=how, child_pid=-1)
            if self._problem_state != "failed":  # a user-mistake message says more than an exit
                self._problem_state = "reconnecting"
                self._problem = f"tracker child process died ({how}); restarting in {delay:.1f} s"

    def _backoff(self, failures: int) -> float:
        """Seconds to wait before restart number `failures` in a row (doubling, capped)."""
        return min(self._backoff_s[1], self._backoff_s[0] * 2 ** max(failures - 1, 0))

    def _shutdown(self, child: _Child, drain: bool = False) -> None:
        """Ask the child to stop (terminate, then kill, if it does not); deliver what it sent
        before it went if `drain`."""
        with contextlib.suppress(OSError), self._send_lock:
            child.conn.send(("stop",))
        self._reap(child, 2.0)
        while drain and self._pump(child, 0.0):
            if not child.conn.poll():
                break
        child.conn.close()
        if self._child is child:
            self._child = None

    @staticmethod
    def _reap(child: _Child, grace_s: float) -> None:
        """Wait for the child to exit; terminate, then kill, one that does not."""
        for end in (None, child.proc.terminate, child.proc.kill):
            if end is not None:
                end()
            try:
                child.proc.wait(timeout=grace_s)
                return
            except subprocess.TimeoutExpired:
                continue


class SurviveTrackerSource(ChildTrackerSource):
    """The VIVE trackers through libsurvive (pysurvive), run in a supervised child process."""

    def __init__(self, config: TrackerConfig, start_timeout_s: float = 30.0) -> None:
        options = {
            "args": list(config.survive_args),
            "sys_path": [config.survive_path] if config.survive_path else [],
        }
        super().__init__(config, SURVIVE_TARGET, options, start_timeout_s)
