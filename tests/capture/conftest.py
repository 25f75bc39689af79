"""Fixtures of the capture tests: a small archive for the QA report and browser tests
(simulated human, robot and rollout episodes, one with a damaged chunk and one left unfinished,
as a killed recorder leaves it)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

NO_DISPLAY = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}


def record_human(root: Path, seconds: float = 2.5) -> Path:
    """One episode recorded by `uvta-capture --sim` (real drivers and emulators)."""
    cmd = [
        sys.executable,
        "-m",
        "uvta.capture.cli",
        "--task",
        "pour",
        "--sim",
        "--episodes",
        "1",
        "--duration",
        str(seconds),
        "--warmup",
        "0.5",
        "--out",
        str(root),
    ]
    for _ in range(2):  # a starved machine can keep an emulator from starting in time: again
        done = subprocess.run(cmd, env=NO_DISPLAY, capture_output=True, text=True, timeout=180)
        if done.returncode == 0 or "no data within" not in done.stderr:
            break
    assert done.returncode == 0, done.stderr
    (path,) = root.rglob("*.mcap")
    return path


def write_robot(path: Path, kind: str, seed: int, seconds: float = 1.5) -> Path:
    """A robot episode from the MuJoCo simulator, the scripted demonstrator at the controls:
    kind "demonstration" (as `uvta-capture --sim --robot` writes) or "rollout" (carrying the
    `uvta.rollout` record `uvta-eval` writes)."""
    from uvta.sim.milestones import score_rollout
    from uvta.sim.mujoco_controller import run_scripted
    from uvta.sim.mujoco_robot import SimRobot
    from uvta.sim.mujoco_task import Layout
    from uvta.sim.robot_episodes import RobotSimOptions, session_metadata, write_log

    options = RobotSimOptions(seed=seed, duration_s=seconds, camera_width=320, camera_height=240)
    robot = SimRobot(options.camera_width, options.camera_height, render=True, seed=seed)
    run_scripted(robot, Layout.sample(seed), seconds)
    score = score_rollout(robot.log)
    meta = session_metadata(options, "liquid_transfer", path.stem, "test", "2026-12-18T10:00:00")
    meta[f"uvta.{kind}"] = {
        "milestones": ";".join(score.achieved),
        "score": str(float(score.score)),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    write_log(path, robot.log, options, meta, "teleop" if kind == "demonstration" else "policy")
    return path


def damage_a_chunk(path: Path) -> None:
    """64 zeroed bytes in the middle of a chunk in the middle of the file."""
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and len(summary.chunk_indexes) > 2
    c = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[
        len(summary.chunk_indexes) // 2
    ]
    with open(path, "r+b") as f:
        f.seek(c.chunk_start_offset + c.chunk_length // 2)
        f.write(bytes(64))


@pytest.fixture(scope="session")
def report_archive(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The archive (its folder is "root"); name -> episode file."""
    root = tmp_path_factory.mktemp("qa") / "archive"
    human = record_human(root / "human")
    eps = {
        "human": human,
        "robot": write_robot(
            root / "liquid_transfer" / "20261218" / "demo.mcap", "demonstration", 1
        ),
        "rollout": write_robot(
            root / "liquid_transfer" / "20261218" / "rollout.mcap", "rollout", 2
        ),
    }
    damaged = human.with_name("damaged.mcap")
    shutil.copy(human, damaged)
    damage_a_chunk(damaged)
    cut = human.with_name("cut.mcap")
    data = human.read_bytes()
    cut.write_bytes(data[: len(data) // 2])  # a killed recording, not yet repaired
    return {**eps, "damaged": damaged, "cut": cut, "root": root}
