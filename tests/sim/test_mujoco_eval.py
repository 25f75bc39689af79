"""`uvta-eval` on a tiny trained policy: N scored rollouts, each a readable robot episode, and a
table that `uvta-score` reads to the same success rate."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from uvta.archive.layout import find_episodes
from uvta.archive.reader import open_episode
from uvta.archive.topics import CAMERA_IMAGE, ROBOT_EE_COMMAND, ROBOT_HAND_COMMAND
from uvta.sim.evaluate import main
from uvta.training.config import load_config
from uvta.training.score import main as score_main

TINY = load_config("tiny")


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def policy(tmp_path_factory: pytest.TempPathFactory, train_tiny_policy) -> Path:
    """A tiny policy trained for a few steps on one MuJoCo robot demonstration."""
    return train_tiny_policy(tmp_path_factory.mktemp("eval_policy"), camera_width=320,
                             camera_height=240)  # fmt: skip


def test_eval_writes_n_scored_rollout_episodes(
    policy: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "eval"
    args = ["--policy", str(policy), "--rollouts", "3", "--seed", "2", "--duration", "1",
            "--camera", "320x240", "--device", "cpu", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    printed = capsys.readouterr()
    assert "rollout 3/3" in printed.err and "SR so far" in printed.err and "ETA" in printed.err
    files = find_episodes(out)
    assert len(files) == 3
    summary = json.loads((out / "summary.json").read_text())
    rows = (out / "rollouts.csv").read_text().splitlines()
    assert rows[0] == "task,rollout,milestones" and len(rows) == 4
    by_rollout = {}
    for f in files:
        ep = open_episode(f)
        assert ep.session["embodiment"] == "robot" and ep.session["task"] == "liquid_transfer"
        meta = ep.metadata["uvta.rollout"]
        by_rollout[int(meta["rollout"])] = meta
        counts = {t: i.count for t, i in ep.topics().items()}
        # 1 s at 30 Hz needs ceil(30 / 8) = 4 plans of 8 executed steps; plus the first state
        assert counts[CAMERA_IMAGE] == counts[ROBOT_EE_COMMAND] == 33
        cmd = next(iter(ep.messages([ROBOT_HAND_COMMAND]))).message
        assert cmd.method in ("policy", "teleop") and len(cmd.positions) == 22
    assert sorted(by_rollout) == [0, 1, 2]
    for i, row in enumerate(rows[1:]):
        assert row == f"liquid_transfer,{i},{by_rollout[i]['milestones']}"
        assert float(by_rollout[i]["score"]) == summary["scores"][i]
    lo, hi = summary["ci95"]
    assert lo <= summary["sr"] <= hi and hi > lo
    assert f"SR {summary['sr']:.1f}" in printed.out
    # the decision counts the rollouts that lifted the cup (reached "draw")
    assert summary["lifted"] == sum("draw" in m["milestones"] for m in by_rollout.values())
    assert f"{summary['right_branch']} of the {summary['lifted']} lifted" in printed.out
    # uvta-score reads the same table to the same rate
    assert score_main([str(out / "rollouts.csv"), "--tasks", "liquid_transfer"]) == 0
    assert f"SR {summary['sr']:5.1f}  (3 rollouts)" in capsys.readouterr().out


def test_eval_refuses_to_overwrite_and_bad_policies(
    policy: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "rollouts.csv").write_text("keep me")
    args = ["--policy", str(policy), "--rollouts", "1", "--out", str(tmp_path)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "--force" in err and err.count("\n") == 1
    assert (tmp_path / "rollouts.csv").read_text() == "keep me"
    assert main(["--policy", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "not a checkpoint" in err and err.count("\n") == 1
