"""The FSR ADC board, emulated in its own process behind a real pty.

Run as `python -m uvta.sim.fsr_emulator --link PATH [--log PATH] [options]`: it streams sample
frames from the scripted scene on its own (skewed) clock, delivers them in USB-like bursts,
answers commands, and applies faults on request (stdin JSON lines, one reply line each on
stdout). `FsrEmulator` spawns and controls it. The stable port path is a symlink that is
re-pointed at a fresh pty on replug, the way udev re-creates /dev/serial/by-id links.

Every sample the board generates is logged (SENT_DTYPE records) with what became of it.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import json
import os
import pty
import select
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import termios
import threading
import time
import tty
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from uvta.drivers.fsr_codec import (
    ADC_MAX,
    OP_PING,
    OP_SET_RATE,
    OP_START,
    OP_STOP,
    Command,
    FrameDecoder,
    encode_reply,
    encode_sample,
)
from uvta.sim.scene import Scene, SceneConfig

# What became of each generated sample frame.
DELIVERED, CORRUPTED, CORRUPTED_DELIMITER, DROPPED, FIFO_FULL, UNPLUGGED = range(6)
SENT_DTYPE = np.dtype(
    [
        ("seq", "<u2"),
        ("t_dev_us", "<u4"),
        ("true_ns", "<i8"),  # time.monotonic_ns() when the board sampled
        ("counts", "<u2", (20,)),
        ("code", "u1"),
    ]
)
_RECORD = struct.Struct("<HIq20HB")  # the same packed layout, written incrementally
assert _RECORD.size == SENT_DTYPE.itemsize


@dataclasses.dataclass
class FsrEmulatorConfig:
    """How the emulated board behaves."""

    rate_hz: float = 1000.0
    skew_ppm: float = 0.0  # device clock runs fast by this much
    offset_us: int = 0  # device time at emulator start (start near 2**32 to test the wrap)
    seq_start: int = 0  # first seq (start near 65535 to test the wrap)
    burst_ms: float = 1.0  # USB poll interval: frames leave in bursts
    jitter_mean_ms: float = 0.2  # extra delivery latency per burst, exponential
    jitter_max_ms: float = 2.0
    noise_counts: int = 2
    seed: int = 0
    scene_seed: int = 0
    scene_t0_ns: int = 0  # host monotonic ns of scene time 0, shared by all emulators; 0: start
    corrupt_rate: float = 0.0  # probability that a wire byte gets one bit flipped
    half_frame_at_start: bool = False  # the host's first read starts mid-frame
    ignore_commands: bool = False  # like older firmware

    def to_args(self) -> list[str]:
        """Command-line options for the emulator process."""
        out: list[str] = []
        for f in dataclasses.fields(self):
            v, flag = getattr(self, f.name), "--" + f.name.replace("_", "-")
            if isinstance(v, bool):
                out += [flag] if v else []
            else:
                out += [flag, str(v)]
        return out


def read_log(path: str | Path) -> np.ndarray:
    """The emulator's sent-frame log as a SENT_DTYPE array (a torn last record is ignored)."""
    data = Path(path).read_bytes()
    n = len(data) // SENT_DTYPE.itemsize
    return np.frombuffer(data, SENT_DTYPE, n).copy()


class _Board:
    """The emulator process: one select loop over stdin (control) and the pty master."""

    def __init__(self, cfg: FsrEmulatorConfig, link: Path, log_path: Path) -> None:
        self.cfg, self.link = cfg, link
        self.rng = np.random.default_rng(cfg.seed)
        self.scene = Scene(SceneConfig(seed=cfg.scene_seed))
        self.log = open(log_path, "wb")  # noqa: SIM115 - open for the process's life
        self.ppid = os.getppid()
        self.t0 = time.monotonic_ns()
        self.scene_t0 = cfg.scene_t0_ns or self.t0
        self.k = 0  # samples generated so far
        self.rate = float(cfg.rate_hz)
        self.anchor = (0, 0.0)  # (k, device-elapsed us of sample k): rate changes re-anchor
        self.streaming = True
        self.bursts: deque[list[Any]] = deque()  # [poll_ns, due_ns, frames]
        self.last_due = self.t0
        self.burst_ns = max(1, int(cfg.burst_ms * 1e6))
        self.next_lat_ns = self.draw_latency()
        self.corrupt_rate = cfg.corrupt_rate
        self.drop_left = 0
        self.half_frame_due = cfg.half_frame_at_start
        self.unplug_until: int | None = None
        self.master: int | None = None
        self.slave: int | None = None
        self.commands = FrameDecoder()
        self.stats = dict(frames=0, written=0, fifo_full=0, commands=0, replies=0, host_opens=0)
        self.stdin_buf = b""
        self.done = False

    # --- the port ---------------------------------------------------------------------------
    def plug(self) -> str:
        """Make a fresh pty and point the stable link at it."""
        self.master, self.slave = pty.openpty()
        tty.setraw(self.slave)  # no echo or line editing before the host configures it
        os.set_blocking(self.master, False)
        fcntl.ioctl(self.master, termios.TIOCPKT, struct.pack("i", 1))  # see host flushes
        name = os.ttyname(self.slave)
        tmp = self.link.with_name(self.link.name + ".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.symlink(name, tmp)
        os.replace(tmp, self.link)
        return name

    def unplug(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.link.unlink()
        for fd in (self.master, self.slave):
            if fd is not None:
                os.close(fd)
        self.master = self.slave = None

    def write(self, data: bytes) -> int:
        """Non-blocking write to the host; a full FIFO takes what fits."""
        if self.master is None or not data:
            return 0
        try:
            return os.write(self.master, data)
        except (BlockingIOError, OSError):
            return 0

    # --- sampling and delivery --------------------------------------------------------------
    def dev_us(self, k: int) -> float:
        """Device-elapsed microseconds at which sample k is taken."""
        k0, us0 = self.anchor
        return us0 + (k - k0) * 1e6 / self.rate

    def now_dev_us(self, now_ns: int) -> float:
        return (now_ns - self.t0) / 1e3 * (1.0 + self.cfg.skew_ppm * 1e-6)

    def generate(self, now: int) -> int | None:
        """Sample everything polled by `now` into bursts; when the next burst will be due.

        A burst's latency is drawn before its poll, so the loop wakes once per burst.
        """
        scale = 1.0 + self.cfg.skew_ppm * 1e-6
        while self.streaming:
            dev = self.dev_us(self.k)
            t_ns = self.t0 + round(dev * 1e3 / scale)
            poll = self.t0 + -(-(t_ns - self.t0) // self.burst_ns) * self.burst_ns
            if poll + self.next_lat_ns > now:
                return max(poll + self.next_lat_ns, self.last_due)
            if not self.bursts or self.bursts[-1][0] != poll:
                self.last_due = max(poll + self.next_lat_ns, self.last_due)
                self.bursts.append([poll, self.last_due, []])
                self.next_lat_ns = self.draw_latency()
            counts = self.scene.fsr_counts((t_ns - self.scene_t0) / 1e9).astype(np.int32)
            if self.cfg.noise_counts:
                n = self.cfg.noise_counts
                counts += self.rng.integers(-n, n + 1, counts.shape[0])
            seq = (self.cfg.seq_start + self.k) & 0xFFFF
            t_dev = round(self.cfg.offset_us + dev) & 0xFFFFFFFF
            self.bursts[-1][2].append((seq, t_dev, t_ns, np.clip(counts, 0, ADC_MAX)))
            self.k += 1
            self.stats["frames"] += 1
        return None

    def draw_latency(self) -> int:
        """Extra USB delivery latency of one burst (ns)."""
        mean, top = self.cfg.jitter_mean_ms, self.cfg.jitter_max_ms
        return int(min(self.rng.exponential(mean), top) * 1e6) if mean > 0 else 0

    def deliver(self, now: int) -> int | None:
        """Write every burst that is due; the due time of the next one."""
        frames = []
        while self.bursts and self.bursts[0][1] <= now:
            frames += self.bursts.popleft()[2]
        if frames:
            self.send_frames(frames)
        return self.bursts[0][1] if self.bursts else None

    def send_frames(self, frames: list[tuple[int, int, int, np.ndarray]]) -> None:
        codes, wires = [], []
        for seq, t_dev, _, counts in frames:
            code = DELIVERED
            if self.master is None:
                code = UNPLUGGED
            elif self.drop_left > 0:
                self.drop_left -= 1
                code = DROPPED
            else:
                wire = encode_sample(seq, t_dev, counts)
                if self.corrupt_rate > 0:
                    wire, code = self.corrupt(wire)
                wires.append(wire)
            codes.append(code)
        n = self.write(b"".join(wires))
        end, w = 0, 0
        for i, code in enumerate(codes):
            if code in (DELIVERED, CORRUPTED, CORRUPTED_DELIMITER):
                end += len(wires[w])
                w += 1
                if end > n:  # did not fit (a cut frame's head stays on the wire as garbage)
                    codes[i] = FIFO_FULL
                    self.stats["fifo_full"] += 1
                else:
                    self.stats["written"] += 1
        for (seq, t_dev, t_ns, counts), code in zip(frames, codes, strict=True):
            self.log.write(_RECORD.pack(seq, t_dev, t_ns, *counts.tolist(), code))

    def corrupt(self, wire: bytes) -> tuple[bytes, int]:
        hit = np.flatnonzero(self.rng.random(len(wire)) < self.corrupt_rate)
        if not hit.size:
            return wire, DELIVERED
        out = bytearray(wire)
        for i in hit:
            out[i] ^= 1 << int(self.rng.integers(8))
        return bytes(out), CORRUPTED_DELIMITER if hit[-1] == len(wire) - 1 else CORRUPTED

    # --- host side: commands and flush notices ----------------------------------------------
    def on_master(self) -> None:
        try:
            data = os.read(self.master, 4096)  # type: ignore[arg-type]
        except OSError:
            return
        if not data:
            return
        if data[0] != termios.TIOCPKT_DATA:  # packet-mode status: the host flushed its input
            if data[0] & termios.TIOCPKT_FLUSHREAD:
                self.on_host_open()
            return
        for f in self.commands.feed(data[1:]):
            if isinstance(f, Command):
                self.on_command(f)

    def on_host_open(self) -> None:
        """pyserial flushes its input when it opens the port: the host has just connected."""
        self.stats["host_opens"] += 1
        emit(event="host_open", ns=time.monotonic_ns())
        if self.half_frame_due:
            self.half_frame_due = False
            self.write(self.half_frame())

    def half_frame(self) -> bytes:
        """The second half of a frame, with its delimiter, as if the host joined mid-frame."""
        return encode_sample(self.cfg.seq_start - 1, 0, np.zeros(20, np.uint16))[26:]

    def on_command(self, c: Command) -> None:
        self.stats["commands"] += 1
        emit(event="command", op=c.op, arg=c.arg, seq=c.seq, ignored=self.cfg.ignore_commands)
        if self.cfg.ignore_commands:
            return
        status = 0
        if c.op == OP_START and not self.streaming:
            self.streaming = True
            self.anchor = (self.k, self.now_dev_us(time.monotonic_ns()))
        elif c.op == OP_STOP:
            self.streaming = False
        elif c.op == OP_SET_RATE:
            status = 0 if self.set_rate(c.arg) else 1
        elif c.op not in (OP_START, OP_PING):
            status = 2
        if self.write(encode_reply(c.seq, status)):
            self.stats["replies"] += 1

    def set_rate(self, hz: float) -> bool:
        if not 1 <= hz <= 10_000:
            return False
        self.anchor = (self.k, self.dev_us(self.k))  # the next sample keeps its time
        self.rate = float(hz)
        return True

    # --- control from the parent ------------------------------------------------------------
    def on_stdin(self) -> None:
        data = os.read(0, 65536)
        if not data:  # the parent closed the pipe or died
            self.done = True
            return
        self.stdin_buf += data
        *lines, self.stdin_buf = self.stdin_buf.split(b"\n")
        for line in lines:
            if line.strip():
                msg: dict[str, Any] = {}
                try:
                    msg = json.loads(line)
                    emit(id=msg.get("id"), ok=True, **self.control(msg))
                except Exception as e:  # report, keep running
                    emit(id=msg.get("id"), ok=False, error=f"{type(e).__name__}: {e}")

    def control(self, msg: dict[str, Any]) -> dict[str, Any]:
        op, now = msg["op"], time.monotonic_ns()
        if op == "unplug":
            if self.master is None:
                raise RuntimeError("already unplugged")
            self.unplug()
            self.unplug_until = now + int(float(msg["seconds"]) * 1e9)
            emit(event="unplug", start_ns=now)
            return {"start_ns": now}
        if op == "corrupt":
            self.corrupt_rate = float(msg["rate"])
        elif op == "drop":
            self.drop_left += int(msg["n"])
        elif op == "garbage":
            junk = self.rng.integers(0, 256, int(msg["n"]), dtype=np.uint8).tobytes()
            return {"written": self.write(junk), "zeros": junk.count(0)}
        elif op == "half_frame":
            return {"written": self.write(self.half_frame())}
        elif op == "set_rate":
            if not self.set_rate(float(msg["hz"])):
                raise ValueError(f"rate {msg['hz']} out of 1..10000 Hz")
        elif op == "stream":
            if msg["on"] and not self.streaming:
                self.anchor = (self.k, self.now_dev_us(now))
            self.streaming = bool(msg["on"])
        elif op == "flush":
            self.log.flush()
        elif op == "exit":
            self.done = True
        elif op != "stats":
            raise ValueError(f"unknown op {op!r}")
        return {**self.stats, "rate_hz": self.rate, "streaming": self.streaming}

    def run(self, use_stdin: bool = True) -> None:
        """Serve until told to exit, stdin closes, or the parent dies."""
        try:
            self._loop(use_stdin)
        finally:
            self.log.close()
            self.unplug()

    def _loop(self, use_stdin: bool) -> None:
        emit(event="ready", pty=self.plug(), link=str(self.link), t0_ns=self.t0)
        last_parent_check = self.t0
        stdin = [0] if use_stdin else []
        while not self.done:
            now = time.monotonic_ns()
            if self.unplug_until is not None and now >= self.unplug_until:
                self.unplug_until = None
                emit(event="replug", end_ns=now, pty=self.plug())
            wake = [t for t in (self.generate(now), self.deliver(now), self.unplug_until) if t]
            timeout = min(0.5, max(0.0, (min(wake) - time.monotonic_ns()) / 1e9)) if wake else 0.5
            fds = stdin if self.master is None else [*stdin, self.master]
            ready, _, _ = select.select(fds, [], [], timeout)
            if self.master is not None and self.master in ready:
                self.on_master()
            if 0 in ready:
                self.on_stdin()
            if now - last_parent_check > 500_000_000:
                last_parent_check = now
                self.done |= os.getppid() != self.ppid  # orphaned: nobody will read us


def emit(**msg: Any) -> None:
    """One JSON line to the controller."""
    sys.stdout.write(json.dumps(msg) + "\n")
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> None:
    """Entry point of the emulator process."""
    p = argparse.ArgumentParser(description="Emulated FSR ADC board on a pty.")
    p.add_argument("--link", required=True, type=Path, help="stable port path (a symlink)")
    p.add_argument("--log", type=Path, default=Path(os.devnull), help="sent-frame log file")
    p.add_argument("--no-control", action="store_true", help="ignore stdin (run from a shell)")
    for f in dataclasses.fields(FsrEmulatorConfig):
        flag, default = "--" + f.name.replace("_", "-"), f.default
        if isinstance(default, bool):
            p.add_argument(flag, action="store_true")
        else:
            p.add_argument(flag, type=type(default), default=default)
    ns = vars(p.parse_args(argv))
    link, log, no_control = ns.pop("link"), ns.pop("log"), ns.pop("no_control")
    board = _Board(FsrEmulatorConfig(**ns), link, log)
    signal.signal(signal.SIGTERM, lambda *_: setattr(board, "done", True))
    if no_control:  # run from a shell: Ctrl-C ends it
        signal.signal(signal.SIGINT, lambda *_: setattr(board, "done", True))
    else:  # Ctrl-C reaches the recorder's whole process group: the recorder stops us
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    board.run(use_stdin=not no_control)


class FsrEmulator:
    """Spawns the emulator process and drives it: `port`, faults, the sent log."""

    def __init__(self, config: FsrEmulatorConfig | None = None, workdir: str | Path | None = None):
        self.config = config or FsrEmulatorConfig()
        self._own_dir = workdir is None
        self._dir = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="fsr-emulator-"))
        self._link = self._dir / "fsr-port"
        self._log = self._dir / "sent.bin"
        self._proc: subprocess.Popen[bytes] | None = None
        self._cond = threading.Condition()
        self._replies: dict[int, dict[str, Any]] = {}
        self._events: list[dict[str, Any]] = []
        self._next_id = 0
        self._final: np.ndarray | None = None

    @property
    def port(self) -> str:
        """The stable port path a driver opens (it survives unplug/replug)."""
        return str(self._link)

    def start(self, timeout_s: float = 15.0) -> FsrEmulator:
        """Spawn the board and return once its pty exists."""
        self._dir.mkdir(parents=True, exist_ok=True)
        root = str(Path(__file__).resolve().parents[1])
        env = {
            **os.environ,
            "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]),
        }
        cmd = [sys.executable, "-m", "uvta.sim.fsr_emulator", "--link", str(self._link)]
        cmd += ["--log", str(self._log), *self.config.to_args()]
        self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        threading.Thread(target=self._read_stdout, name="fsr-emulator-io", daemon=True).start()
        if self.wait_event("ready", timeout_s) is None:
            self.stop()
            raise RuntimeError(f"FSR emulator did not start within {timeout_s} s")
        return self

    def _read_stdout(self) -> None:
        assert self._proc is not None and self._proc.stdout is not None
        for line in self._proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                continue  # not ours
            with self._cond:
                if "id" in msg:
                    self._replies[msg["id"]] = msg
                else:
                    self._events.append(msg)
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def _call(self, op: str, timeout_s: float = 10.0, **args: Any) -> dict[str, Any]:
        if self._proc is None or self._proc.poll() is not None:
            raise RuntimeError("FSR emulator is not running")
        with self._cond:
            self._next_id += 1
            rid = self._next_id
        line = json.dumps({"op": op, "id": rid, **args}) + "\n"
        self._proc.stdin.write(line.encode())  # type: ignore[union-attr]
        self._proc.stdin.flush()  # type: ignore[union-attr]
        with self._cond:
            ok = self._cond.wait_for(
                lambda: rid in self._replies or self._proc.poll() is not None,  # type: ignore[union-attr]
                timeout_s,
            )
            reply = self._replies.pop(rid, None)
        if not ok or reply is None:
            raise RuntimeError(f"FSR emulator gave no answer to {op!r}")
        if not reply["ok"]:
            raise RuntimeError(f"FSR emulator refused {op!r}: {reply['error']}")
        return reply

    def events(self, kind: str | None = None) -> list[dict[str, Any]]:
        """Events so far (ready, host_open, command, unplug, replug), optionally of one kind."""
        with self._cond:
            return [e for e in self._events if kind is None or e["event"] == kind]

    def wait_event(self, kind: str, timeout_s: float = 10.0, count: int = 1) -> dict | None:
        """The `count`-th event of `kind`, waiting for it up to `timeout_s`; None on timeout."""
        with self._cond:
            self._cond.wait_for(lambda: len(self._kind(kind)) >= count, timeout_s)
            got = self._kind(kind)
        return got[count - 1] if len(got) >= count else None

    def _kind(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in self._events if e["event"] == kind]

    def unplug(self, seconds: float) -> int:
        """Pull the cable for `seconds` (the board keeps counting); returns the start ns."""
        return self._call("unplug", seconds=seconds)["start_ns"]

    def corrupt(self, rate: float) -> None:
        """Flip one bit in each wire byte with probability `rate` from now on."""
        self._call("corrupt", rate=rate)

    def drop(self, n: int) -> None:
        """Skip writing the next `n` frames (their seq is spent)."""
        self._call("drop", n=n)

    def garbage(self, nbytes: int) -> dict[str, Any]:
        """Write `nbytes` random bytes between frames; the reply counts the zeros among them."""
        return self._call("garbage", n=nbytes)

    def half_frame(self) -> None:
        """Write the second half of a frame now."""
        self._call("half_frame")

    def set_rate(self, hz: float) -> None:
        """Change the sample rate as the set-rate command would."""
        self._call("set_rate", hz=hz)

    def stream(self, on: bool) -> None:
        """Start or stop sample streaming as the start/stop commands would."""
        self._call("stream", on=on)

    def stats(self) -> dict[str, Any]:
        """The board's counters (frames, written, fifo_full, commands, replies, rate_hz...)."""
        return self._call("stats")

    def sent(self) -> np.ndarray:
        """Every sample frame generated so far, with its fate (SENT_DTYPE)."""
        if self._proc is not None and self._proc.poll() is None:
            self._call("flush")
            return read_log(self._log)
        return self._final if self._final is not None else read_log(self._log)

    def stop(self) -> None:
        """End the process (keeping the log for `sent()`); safe to call twice."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        with contextlib.suppress(OSError):
            proc.stdin.close()  # type: ignore[union-attr]  # EOF: the board exits
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if self._log.exists():
            self._final = read_log(self._log)
        if self._own_dir:
            shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> FsrEmulator:
        return self.start() if self._proc is None else self

    def __exit__(self, *exc: object) -> None:
        self.stop()


if __name__ == "__main__":
    main()
