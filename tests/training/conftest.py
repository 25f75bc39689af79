"""Simulated archives for the training tests: robot episodes written by the robot simulator,
one human episode recorded by `uvta-capture --sim` through the real drivers and emulators."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from uvta.archive.layout import find_episodes
from uvta.sim.robot_episodes import RobotSimOptions, session_metadata, write_robot_episode


def write_robot(path: Path, seed: int, duration_s: float = 4.0) -> Path:
    """One simulated robot episode (small camera frames to keep tests quick)."""
    options = RobotSimOptions(seed=seed, duration_s=duration_s, camera_width=320,
                              camera_height=240)  # fmt: skip
    meta = session_metadata(options, "liquid_transfer", path.stem, "test", "2026-12-14T10:00:00")
    write_robot_episode(path, options, meta)
    return path


@pytest.fixture(scope="session")
def robot_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three robot episodes of 4 s."""
    root = tmp_path_factory.mktemp("robot")
    for seed in range(3):
        write_robot(root / f"robot_{seed}.mcap", seed)
    return root


@pytest.fixture(scope="session")
def human_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One human episode of 7 s recorded from the simulated rig by the capture command."""
    root = tmp_path_factory.mktemp("human")
    cmd = [sys.executable, "-m", "uvta.capture.cli", "--task", "liquid_transfer", "--sim",
           "--episodes", "1", "--duration", "7", "--warmup", "2", "--out", str(root)]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert len(find_episodes(root)) == 1
    return root


@pytest.fixture
def make_robot_episode() -> Callable[..., Path]:
    """write_robot(path, seed, duration_s=4.0) for tests that need their own episodes."""
    return write_robot
