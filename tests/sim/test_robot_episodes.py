"""`uvta-capture --sim --robot`: simulated robot teleoperation episodes in the robot contract."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from uvta.archive.layout import find_episodes
from uvta.archive.reader import open_episode
from uvta.archive.topics import (
    CAMERA_IMAGE,
    ROBOT_EE_COMMAND,
    ROBOT_EE_POSE,
    ROBOT_HAND_COMMAND,
    ROBOT_HAND_STATE,
    robot_deformation_topic,
)
from uvta.capture.cli import main
from uvta.hand import FINGERS


def test_robot_episodes_hold_every_contract_topic_at_its_rate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["--task", "liquid_transfer", "--sim", "--robot", "--episodes", "2",
                 "--duration", "1.5", "--out", str(tmp_path)])  # fmt: skip
    assert code == 0
    files = find_episodes(tmp_path)
    assert len(files) == 2 and all("liquid_transfer" in str(f) for f in files)
    ep = open_episode(files[0])
    assert ep.session["embodiment"] == "robot" and ep.session["task"] == "liquid_transfer"
    assert ep.metadata["uvta.scene"]["full"] in ("true", "false")
    assert ep.metadata["uvta.demonstration"]["score"] == "0.0"  # 1.5 s: before the grasp
    counts = {t: i.count for t, i in ep.topics().items()}
    # every stream once per 30 Hz control period, plus the starting state
    assert counts[CAMERA_IMAGE] == 46
    for topic in (ROBOT_EE_POSE, ROBOT_EE_COMMAND, ROBOT_HAND_STATE, ROBOT_HAND_COMMAND):
        assert counts[topic] == 46
    for f in FINGERS:
        assert counts[robot_deformation_topic(f)] == 46
    log = [m.log_time_ns for m in ep.messages()]
    assert (np.diff(log) >= 0).all()
    cmd = [m.message for m in ep.messages([ROBOT_HAND_COMMAND])]
    assert len(cmd[0].positions) == 22 and cmd[0].names[0] == "thumb_CMC_FE"

    # the simulated wrist follows its commands closely but not exactly: each command is paired
    # with the state it starts from, the arm's weld is soft, and while a demonstration is
    # recorded the executed wrist is pushed up to 2.5 cm off the logged command (DART)
    def xyz(m: object) -> np.ndarray:
        p = m.message.pose.position  # type: ignore[attr-defined]
        return np.array([p.x, p.y, p.z])

    want = [xyz(m) for m in ep.messages([ROBOT_EE_COMMAND])]
    got = [xyz(m) for m in ep.messages([ROBOT_EE_POSE])]
    err = np.linalg.norm(np.array(want) - np.array(got), axis=1)
    assert 0.0 < err[1:].max() < 0.045 and np.linalg.norm(want[-1] - want[0]) > 0.05
    assert "robot, cup" in capsys.readouterr().out


def test_robot_mode_needs_the_simulated_rig(tmp_path: Path) -> None:
    assert main(["--task", "t", "--rig", str(tmp_path / "r.toml"), "--robot",
                 "--out", str(tmp_path)]) == 2  # fmt: skip
