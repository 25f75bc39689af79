"""Ctrl-C during `uvta-train`: one line, within 2 s, the finished checkpoints kept."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from uvta.training.checkpoint import load_checkpoint


@pytest.mark.timeout(300)
def test_ctrl_c_stops_training_in_one_line_keeping_checkpoints(
    robot_dir: Path, tmp_path: Path, stop_deadline: float
) -> None:
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "uvta.training.cli", "--archives", str(robot_dir),
           "--task", "liquid_transfer", "--out", str(out), "--config", "tiny",
           "--epochs", "500", "--cache", str(tmp_path / "cache"), "--holdout", "1",
           "--device", "cpu"]  # fmt: skip
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    assert proc.stderr is not None
    for line in proc.stderr:
        if line.startswith("saved "):  # the first checkpoint is on disk
            break
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=30)
    took = time.monotonic() - sent
    rest = proc.stderr.read()  # EOF once the loader workers, holding it too, are gone
    assert time.monotonic() - sent < 10, "the workers outlived their parent"
    assert "Traceback" not in rest and "KeyboardInterrupt" not in rest, rest
    last = rest.strip().splitlines()[-1]
    assert proc.returncode == 130 and last.startswith("uvta-train: stopped (Ctrl-C)"), rest
    assert took < stop_deadline, took
    assert load_checkpoint(out / "checkpoints" / "epoch_0001").trainer_state
    # the run is kept: a second start onto it is refused unless it resumes
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and "--resume" in again.stderr
    assert "Traceback" not in again.stderr
