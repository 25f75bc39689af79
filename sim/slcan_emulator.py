"""An slcan (Lawicel ASCII) USB-CAN adapter on a pty, with the exoskeleton's nodes behind it.

`python -m uvta.sim.slcan_emulator` opens a pty, prints `pty <slave path>` and then speaks
Lawicel on it the way python-can's `slcan` interface expects: commands `C`, `O`, `L`, `Sn`,
`sxxyy`, `V`, `v`, `N`, `F`, `Zn`, `M`/`m` and an empty line are answered CR (BEL for an
unknown or ill-timed one), frames `tiiildd..` / `Tiiiiiiiildd..` are acknowledged `z` / `Z`
and go to the encoder nodes; the nodes' frames go to the host as `tiiildd..` (plus a 4-digit
millisecond stamp after `Z1`) while the channel is open. Writes are non-blocking: what a full
pty would not take is dropped and counted, as adapter firmware does.

Control on stdin, one line each, answered `ok [...]` on stdout: `silence N S`, `duplicate N`,
`drop N K`, `sync HZ` (the adapter generates SYNC itself; 0 stops; its own SYNC is not echoed
to the host), `garble N` (N malformed frame lines to the host, as a noisy bus or a failing
adapter sends), `dump PATH` (the sent log as .npz), `stats`, `quit`. It exits on stdin EOF or
when its parent dies. `SlcanEmulator` runs and drives that process.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import pty
import select
import signal
import subprocess
import sys
import time
import tty
from collections import Counter
from pathlib import Path

import can

from uvta.drivers.exo_codec import SYNC_ID, ExoCalibration
from uvta.sim.exo_emulator import EmulatorConfig, EmulatorLog, NodeSet, SyncClock

_OK, _BELL = b"\r", b"\a"
_OUT_LIMIT = 16384  # bytes the adapter buffers for the host before it drops frames


class LawicelAdapter:
    """The adapter's side of the Lawicel protocol: host bytes in, frames to the nodes."""

    def __init__(self, nodes: NodeSet, write_fd: int) -> None:
        self.nodes = nodes
        self._fd = write_fd
        self._in = bytearray()
        self._out = bytearray()
        self.is_open = False
        self.timestamps = False
        self.stats: Counter[str] = Counter()

    def feed(self, data: bytes, now: float) -> None:
        """Handle the bytes the host wrote: each command ends with CR."""
        self._in += data
        *lines, rest = self._in.split(b"\r")
        self._in = bytearray(rest)
        for line in lines:
            self._out += self._command(bytes(line), now)

    def to_host(self, msg: can.Message) -> bool:
        """Queue a CAN frame for the host; False if the channel is closed or the buffer full."""
        if not self.is_open:
            self.stats["closed_drops"] += 1
            return False
        if len(self._out) > _OUT_LIMIT:
            self.stats["overflow_drops"] += 1
            return False
        line = f"t{msg.arbitration_id:03X}{msg.dlc}{msg.data.hex().upper()}"
        if self.timestamps:  # Z1: milliseconds, wrapping at 60000 as Lawicel specifies
            line += f"{int(time.monotonic() * 1000) % 60000:04X}"
        self._out += line.encode() + _OK
        self.stats["frames_to_host"] += 1
        return True

    def garble(self, n: int) -> None:
        """Queue `n` malformed frame lines for the host (cut short, bad hex)."""
        for k in range(n):
            self._out += (b"t18", b"t1818ZZ", b"t7")[k % 3] + _OK
            self.stats["garbled_lines"] += 1

    def pending(self) -> bool:
        """Whether bytes wait to be written to the host."""
        return bool(self._out)

    def flush(self) -> None:
        """Write what the pty takes now (non-blocking)."""
        if not self._out:
            return
        try:
            n = os.write(self._fd, self._out)
        except BlockingIOError:
            return
        del self._out[:n]

    def _command(self, line: bytes, now: float) -> bytes:
        if not line:
            return _OK
        cmd = line[:1]
        if cmd in (b"t", b"T", b"r", b"R"):
            return self._frame(line, now)
        self.stats[f"cmd {cmd.decode(errors='replace')}"] += 1
        if cmd in (b"O", b"L"):
            self.is_open = True
        elif cmd == b"C":
            self.is_open = False
        elif cmd in (b"S", b"s") and not self.is_open and len(line) > 1:
            pass  # bit timing: the pty has none to set
        elif cmd == b"V":
            return b"V1013\r"
        elif cmd == b"v":
            return b"v0107\r"
        elif cmd == b"N":
            return b"NEXO1\r"
        elif cmd == b"F":
            return b"F00\r"
        elif cmd == b"Z" and line[1:] in (b"0", b"1"):
            self.timestamps = line[1:] == b"1"
        elif cmd not in (b"M", b"m"):
            return _BELL
        return _OK

    def _frame(self, line: bytes, now: float) -> bytes:
        extended = line[:1] in (b"T", b"R")
        n_id = 8 if extended else 3
        try:
            can_id = int(line[1 : 1 + n_id], 16)
            dlc = int(line[1 + n_id : 2 + n_id])
            data = bytes.fromhex(line[2 + n_id : 2 + n_id + 2 * dlc].decode())
        except ValueError:
            self.stats["bad_frames"] += 1
            return _BELL
        if not self.is_open or dlc > 8:
            return _BELL
        self.stats["frames_from_host"] += 1
        if can_id == SYNC_ID and not extended and data:
            self.nodes.answer_sync(data[0], now, self.to_host)
        return b"Z\r" if extended else b"z\r"


def serve(nodes: NodeSet, control_in: int, control_out) -> None:
    """Run the adapter on a new pty until `quit`, stdin EOF or the parent's death."""
    master, slave = pty.openpty()
    tty.setraw(slave)  # no echo, no CR/LF translation before the host opens it
    os.set_blocking(master, False)
    adapter = LawicelAdapter(nodes, master)
    print(f"pty {os.ttyname(slave)}", file=control_out, flush=True)
    parent = os.getppid()
    sync: SyncClock | None = None
    next_hb = time.monotonic()
    ctrl = bytearray()
    while True:
        wake = min(next_hb, sync.due if sync else next_hb, time.monotonic() + 0.5)
        wait = max(0.0, wake - time.monotonic())
        writers = [master] if adapter.pending() else []
        readable, _, _ = select.select([master, control_in], writers, [], wait)
        now = time.monotonic()
        if master in readable:
            with contextlib.suppress(BlockingIOError):
                adapter.feed(os.read(master, 65536), now)
        if control_in in readable:
            chunk = os.read(control_in, 4096)
            if not chunk:
                return
            ctrl += chunk
            while b"\n" in ctrl:
                line, _, rest = bytes(ctrl).partition(b"\n")
                ctrl = bytearray(rest)
                reply, sync = _control(line.decode().split(), nodes, adapter, sync)
                print(reply, file=control_out, flush=True)
                if reply == "ok bye":
                    return
        if sync is not None and (counter := sync.tick(now)) is not None:
            nodes.answer_sync(counter, now, adapter.to_host)
        if now >= next_hb:
            next_hb = nodes.send_heartbeats(now, adapter.to_host)
        adapter.flush()
        if os.getppid() != parent:
            return


def _control(
    words: list[str], nodes: NodeSet, adapter: LawicelAdapter, sync: SyncClock | None
) -> tuple[str, SyncClock | None]:
    """Carry out one control command; returns the reply line and the SYNC generator."""
    try:
        cmd, args = words[0], words[1:]
        if cmd == "silence":
            nodes.silence(int(args[0]), float(args[1]))
        elif cmd == "duplicate":
            nodes.duplicate_next(int(args[0]))
        elif cmd == "drop":
            nodes.drop_next(int(args[0]), int(args[1]))
        elif cmd == "sync":
            sync = SyncClock(float(args[0])) if float(args[0]) > 0 else None
        elif cmd == "garble":
            adapter.garble(int(args[0]))
        elif cmd == "dump":
            nodes.log().save(args[0])
        elif cmd == "stats":
            return "ok " + json.dumps({**nodes.stats, **adapter.stats}), sync
        elif cmd == "quit":
            return "ok bye", sync
        else:
            return f"error unknown command {cmd!r}", sync
    except (IndexError, ValueError) as e:
        return f"error {e}", sync
    return "ok", sync


class SlcanEmulator:
    """Runs the slcan adapter emulator in its own process; `channel` is its pty path."""

    def __init__(self, workdir: str | Path, config: EmulatorConfig | None = None) -> None:
        self.workdir = Path(workdir)
        self.config = config or EmulatorConfig()
        self.channel = ""
        self._proc: subprocess.Popen[str] | None = None

    def start(self) -> SlcanEmulator:
        """Spawn the process and wait for its pty; returns self."""
        cal = self.workdir / "slcan_emulator_calibration.toml"
        self.config.calibration.dump(cal)
        cfg = self.config
        nodes = ",".join(str(n) for n in cfg.nodes)
        root = str(Path(__file__).resolve().parents[1])
        env = {
            **os.environ,
            "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]),
        }
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "uvta.sim.slcan_emulator", "--seed", str(cfg.seed),
             "--nodes", nodes, "--noise", str(cfg.noise_counts), "--calibration", str(cal)]
            + ([] if cfg.scene_t0 is None else ["--scene-t0", repr(cfg.scene_t0)]),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1, env=env,
        )  # fmt: skip
        line = self._proc.stdout.readline().split()  # type: ignore[union-attr]
        if len(line) != 2 or line[0] != "pty":
            self.close()
            raise RuntimeError(f"slcan emulator did not start: {line}")
        self.channel = line[1]
        return self

    def __enter__(self) -> SlcanEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def command(self, line: str) -> str:
        """Send one control line; returns the reply after `ok`, raising on an error reply."""
        assert self._proc is not None and self._proc.stdin and self._proc.stdout
        self._proc.stdin.write(line + "\n")
        self._proc.stdin.flush()
        reply = self._proc.stdout.readline().strip()
        if not reply.startswith("ok"):
            raise RuntimeError(f"slcan emulator: {line!r} -> {reply!r}")
        return reply[2:].strip()

    def silence(self, node: int, seconds: float) -> None:
        """Node `node` sends nothing for `seconds`."""
        self.command(f"silence {node} {seconds}")

    def duplicate_next(self, node: int) -> None:
        """Node `node` sends its next TPDO twice."""
        self.command(f"duplicate {node}")

    def drop_next(self, node: int, k: int) -> None:
        """Node `node` skips its next `k` TPDOs."""
        self.command(f"drop {node} {k}")

    def generate_sync(self, rate_hz: float | None) -> None:
        """The adapter sends SYNC itself at `rate_hz` (None stops)."""
        self.command(f"sync {rate_hz or 0}")

    def garble(self, n: int) -> None:
        """The adapter sends `n` malformed frame lines to the host."""
        self.command(f"garble {n}")

    def stats(self) -> dict[str, int]:
        """The nodes' and the adapter's counters."""
        return json.loads(self.command("stats"))

    def log(self) -> EmulatorLog:
        """What the nodes sent so far."""
        path = self.workdir / "slcan_emulator_log.npz"
        self.command(f"dump {path}")
        return EmulatorLog.load(path)

    def close(self) -> None:
        """Stop the process; safe twice."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            proc.stdin.close()  # type: ignore[union-attr]
            proc.wait(timeout=5.0)
        except (OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait()
        proc.stdout.close()  # type: ignore[union-attr]


def main(argv: list[str] | None = None) -> None:
    """Command line entry: run the adapter emulator on stdin/stdout control."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--nodes", default="1,2,3,4,5,6")
    p.add_argument("--noise", type=int, default=1, help="encoder noise, +-counts")
    p.add_argument("--calibration", help="TOML file with the emulated mounting zero/direction")
    p.add_argument("--scene-t0", type=float, help="time.monotonic() of scene time 0")
    a = p.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C hits the group: closing stdin stops us
    cal = ExoCalibration.load(a.calibration) if a.calibration else ExoCalibration()
    nodes = tuple(int(n) for n in a.nodes.split(","))
    cfg = EmulatorConfig(
        seed=a.seed, nodes=nodes, calibration=cal, noise_counts=a.noise, scene_t0=a.scene_t0
    )
    with contextlib.suppress(BrokenPipeError):  # the controlling process went away
        serve(NodeSet(cfg), sys.stdin.fileno(), sys.stdout)


if __name__ == "__main__":
    main()
