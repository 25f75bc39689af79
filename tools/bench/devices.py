"""Device-layer benchmark: FSR at 1 kHz and the exo at 500 Hz against their emulators.

    python tools/bench/devices.py [--seconds 60] [--baseline-seconds 15]

Both drivers run together for `--seconds`, each against its emulator in its own process
over a real pty (the FSR board; the exo behind an emulated slcan adapter). Prints, per
device, samples expected (from the emulator's own log) / received / lost and the driver's
CPU share of one core. Then, as a baseline measured in the same run, the naive readers
(pyserial `read_until` per FSR frame; python-can's stock slcan reader) on the same emulators,
and the CPU ratio of ours to theirs. Targets: 0 lost; FSR + exo drivers < 25% of one core.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import can
import numpy as np
import serial

from uvta.drivers.base import Sample, thread_cpu_seconds
from uvta.drivers.exo import ExoConfig, ExoDriver
from uvta.drivers.exo_codec import sync_message
from uvta.drivers.fsr import FsrConfig, FsrDriver
from uvta.drivers.fsr_codec import FrameError, decode_frame
from uvta.sim.exo_emulator import EmulatorConfig
from uvta.sim.fsr_emulator import DELIVERED, FsrEmulator, FsrEmulatorConfig
from uvta.sim.slcan_emulator import SlcanEmulator


class Counter:
    """A sink that counts samples and remembers the seq range."""

    def __init__(self) -> None:
        self.n = 0
        self.seqs: list[int] = []

    def __call__(self, s: Sample) -> None:
        self.n += 1
        self.seqs.append(s.seq)


def run_ours(seconds: float, work: Path) -> dict[str, dict[str, float]]:
    """Both drivers together; returns per-device results."""
    with FsrEmulator(FsrEmulatorConfig(rate_hz=1000), workdir=work / "fsr") as fsr_emu:
        (work / "exo").mkdir(exist_ok=True)
        with SlcanEmulator(work / "exo", EmulatorConfig()) as exo_emu:
            fsr = FsrDriver(FsrConfig(port=fsr_emu.port, rate_hz=1000))
            exo = ExoDriver(ExoConfig(interface="slcan", channel=exo_emu.channel, rate_hz=500))
            got_fsr, got_exo = Counter(), Counter()
            fsr.start(got_fsr)
            exo.start(got_exo)
            time.sleep(1.0)  # settle: opening, first reads
            cpu0 = {"fsr": fsr.health().cpu_s, "exo": exo.health().cpu_s}
            n0 = {"fsr": got_fsr.n, "exo": got_exo.n}
            t0 = time.monotonic()
            while time.monotonic() - t0 < seconds:
                time.sleep(min(5.0, seconds - (time.monotonic() - t0)) or 0.01)
                print(
                    f"  {time.monotonic() - t0:5.0f} s  fsr {got_fsr.n}  exo {got_exo.n}",
                    flush=True,
                )
            wall = time.monotonic() - t0
            cpu1 = {"fsr": fsr.health().cpu_s, "exo": exo.health().cpu_s}
            n1 = {"fsr": got_fsr.n, "exo": got_exo.n}
            fsr_h, exo_h = fsr.health(), exo.health()
            fsr.stop()
            exo.stop()
            sent = fsr_emu.sent()
        # FSR: what the board delivered between the first and the last frame received (the
        # driver's seq is unwrapped from the first frame it saw; the board starts at seq 0)
        lo, hi = got_fsr.seqs[0], got_fsr.seqs[-1]
        seq = sent["seq"].astype(np.int64)
        seq = seq + 65536 * np.concatenate([[0], np.cumsum(np.diff(seq) < 0)])  # unwrap u16
        window = (seq >= lo) & (seq <= hi)
        fsr_expected = int((sent["code"][window] == DELIVERED).sum())
        exo_expected = got_exo.seqs[-1] - got_exo.seqs[0] + 1  # every SYNC period we sent
    return {
        "fsr": {
            "expected": fsr_expected,
            "received": len(got_fsr.seqs),
            "lost": fsr_expected - len(got_fsr.seqs),
            "driver_dropped": fsr_h.dropped,
            "crc_errors": fsr_h.crc_errors,
            "rate": (n1["fsr"] - n0["fsr"]) / wall,
            "cpu": (cpu1["fsr"] - cpu0["fsr"]) / wall,
        },
        "exo": {
            "expected": exo_expected,
            "received": len(got_exo.seqs),
            "lost": exo_expected - len(got_exo.seqs),
            "driver_dropped": exo_h.dropped,
            "crc_errors": 0,
            "rate": (n1["exo"] - n0["exo"]) / wall,
            "cpu": (cpu1["exo"] - cpu0["exo"]) / wall,
        },
    }


def _naive_fsr(port: str, stop: threading.Event, out: dict[str, float]) -> None:
    tid = threading.get_native_id()
    ser = serial.serial_for_url(port, timeout=0.1)
    n = 0
    try:
        while not stop.is_set():
            packet = ser.read_until(b"\x00")
            try:
                decode_frame(packet[:-1])
                n += 1
            except FrameError:
                pass
    finally:
        out["cpu"] = thread_cpu_seconds([tid])
        out["n"] = n
        ser.close()


def _naive_exo(channel: str, stop: threading.Event, out: dict[str, float]) -> None:
    tid = threading.get_native_id()
    bus = can.Bus(interface="slcan", channel=channel, bitrate=1_000_000)
    n, counter, period, due = 0, 0, 0.002, time.monotonic()
    try:
        while not stop.is_set():  # one thread sends SYNC and reads, like a simple script
            now = time.monotonic()
            if now >= due:
                counter = counter % 240 + 1
                bus.send(sync_message(counter))
                due += period
            msg = bus.recv(timeout=max(0.0, due - time.monotonic()))
            if msg is not None and 0x181 <= msg.arbitration_id <= 0x186:
                n += 1
    finally:
        out["cpu"] = thread_cpu_seconds([tid])
        out["n"] = n / 6
        bus.shutdown()


def _timed(target, channel: str, seconds: float) -> dict[str, float]:
    """Run one naive reader thread for `seconds`; its CPU share and sample rate."""
    stop, out = threading.Event(), {}
    th = threading.Thread(target=target, args=(channel, stop, out))
    t0 = time.monotonic()
    th.start()
    time.sleep(seconds)
    stop.set()
    th.join()
    return {"cpu": out["cpu"] / (time.monotonic() - t0), "rate": out["n"] / seconds}


def run_baseline(seconds: float, work: Path) -> dict[str, dict[str, float]]:
    """The naive readers on the same emulators, one after the other."""
    res: dict[str, dict[str, float]] = {}
    with FsrEmulator(FsrEmulatorConfig(rate_hz=1000), workdir=work / "fsr-base") as emu:
        res["fsr"] = _timed(_naive_fsr, emu.port, seconds)
    (work / "exo-base").mkdir(exist_ok=True)
    with SlcanEmulator(work / "exo-base", EmulatorConfig()) as emu:
        res["exo"] = _timed(_naive_exo, emu.channel, seconds)
    return res


def main() -> None:
    """Run and print the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--baseline-seconds", type=float, default=15.0)
    a = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="uvta-bench-") as d:
        work = Path(d)
        print(f"ours: FSR 1 kHz + exo 500 Hz together for {a.seconds:.0f} s")
        ours = run_ours(a.seconds, work)
        print(f"baseline: naive readers, {a.baseline_seconds:.0f} s each")
        base = run_baseline(a.baseline_seconds, work)
    print()
    print(
        f"{'device':<6}{'expected':>10}{'received':>10}{'lost':>7}{'rate/s':>9}"
        f"{'cpu ours':>10}{'cpu naive':>11}{'naive rate':>12}{'ours/naive':>12}"
    )
    for name in ("fsr", "exo"):
        o, b = ours[name], base[name]
        print(
            f"{name:<6}{o['expected']:>10}{o['received']:>10}{o['lost']:>7}{o['rate']:>9.1f}"
            f"{o['cpu']:>9.1%}{b['cpu']:>11.1%}{b['rate']:>12.1f}"
            f"{o['cpu'] / b['cpu'] if b['cpu'] else float('nan'):>11.2f}x"
        )
    total = ours["fsr"]["cpu"] + ours["exo"]["cpu"]
    print(
        f"\nFSR + exo drivers together: {total:.1%} of one core (target < 25%); "
        f"lost {ours['fsr']['lost'] + ours['exo']['lost']} (target 0)"
    )


if __name__ == "__main__":
    main()
