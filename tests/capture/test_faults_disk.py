"""Disk full while recording: `uvta-capture --sim` with a size-limited episode file.

The limit is RLIMIT_FSIZE, set by `resource.setrlimit` in the recording process (with SIGXFSZ
ignored), so a write past it fails with EFBIG just as one on a full disk fails with ENOSPC; no
root and no tmpfs are needed. The emulators' own logs stay far below it.
"""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from uvta.archive.reader import open_episode
from uvta.archive.topics import FSR
from uvta.archive.writer import is_finished

LIMIT = 3_000_000  # bytes any one file of the recording process may reach

_RUN = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG from write(), not a killed process
resource.setrlimit(resource.RLIMIT_FSIZE, ({limit}, {limit}))
from uvta.capture.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.fixture(scope="module")
def full(tmp_path_factory: pytest.TempPathFactory) -> tuple[subprocess.CompletedProcess, Path]:
    base = tmp_path_factory.mktemp("diskfull")
    cmd = [sys.executable, "-c", _RUN.format(limit=LIMIT), "--task", "full", "--sim"]
    cmd += ["--episodes", "1", "--duration", "8", "--warmup", "0.5", "--out", str(base / "a")]
    env = {**os.environ, "TMPDIR": str(base)}
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=90, env=env)
    paths = list((base / "a" / "full").rglob("*.mcap"))
    assert len(paths) == 1, (paths, done.stderr)
    return done, paths[0]


def test_disk_full_stops_cleanly_and_tells_the_user(full) -> None:
    done, path = full
    assert done.returncode == 1, done.stderr  # a write error is a failed run
    assert "Traceback" not in done.stderr, done.stderr
    assert "File too large" in done.stderr and "recording to this file stopped" in done.stderr
    assert str(path) in done.stdout and "DEGRADED" in done.stdout
    assert "file write failed" in done.stdout, done.stdout


def test_disk_full_leaves_a_valid_episode_of_everything_written(full) -> None:
    _, path = full
    assert is_finished(path) and path.stat().st_size <= LIMIT
    ep = open_episode(path)  # the one reader takes it: summary section, index, metadata
    summary = ep.summary
    assert summary["degraded"] == "true" and "File too large" in summary["write_error"]
    fsr = [m.message.seq for m in ep.messages([FSR])]
    assert len(fsr) > 500 and int(summary["samples.fsr"]) == len(fsr)
    assert all(b - a == 1 for a, b in itertools.pairwise(fsr))  # a gapless prefix
    (w,) = [w for w in json.loads(summary["faults"]) if w["kind"] == "recorder"]
    assert w["lost"] > 0 and "File too large" in w["message"]
    assert {"uvta.session", "uvta.calibration", "uvta.clock"} <= set(ep.metadata)
