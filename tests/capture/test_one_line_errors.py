"""Every mistake a newcomer makes on the command line is one line naming the bad input and
what to do (exit code 2, no traceback), before anything is started or written; and a rig
device that never answers stops the run at start, naming it, with no episode on disk."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import uvta.capture.cli as capture_cli
from uvta.archive.reader import open_episode
from uvta.calibration import cli as calibration_cli
from uvta.capture import retarget_archive
from uvta.sim.robot_episodes import RobotSimOptions, session_metadata, write_robot_episode
from uvta.training import cli as training_cli


def _one_line(err: str, prog: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(prog), err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize(
    "flag,value",
    [
        ("--duration", "nan"),
        ("--duration", "inf"),
        ("--duration", "1e9"),
        ("--duration", "-1"),
        ("--warmup", "-5"),
        ("--warmup", "nan"),
    ],
)
def test_capture_refuses_numbers_that_cannot_be_meant(
    flag: str, value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["--task", "t", "--sim", "--episodes", "1", "--out", str(tmp_path), flag, value]
    assert capture_cli.main(argv) == 2
    line = _one_line(capsys.readouterr().err, "uvta-capture:")
    assert f"{flag} {float(value)}" in line
    assert not list(tmp_path.rglob("*.mcap"))


def test_a_device_that_never_answers_fails_at_start_naming_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # an exoskeleton on a CAN bus where no node is powered: the driver starts, nothing comes
    rig = tmp_path / "rig.toml"
    rig.write_text('[exo]\ninterface = "virtual"\nchannel = "no-nodes-here"\n')
    monkeypatch.setattr(capture_cli, "_ANSWER_S", 2.0)  # instead of 30 s
    out = tmp_path / "archive"
    argv = ["--task", "t", "--rig", str(rig), "--episodes", "1", "--duration", "2"]
    assert capture_cli.main([*argv, "--warmup", "0", "--out", str(out)]) == 2
    line = _one_line(capsys.readouterr().err.split("\n", 2)[-1], "uvta-capture:")
    assert "exo (virtual no-nodes-here): no data" in line
    assert not list(out.rglob("*.mcap"))


def test_enter_then_end_of_input_leaves_no_empty_episode(tmp_path: Path) -> None:
    # an Enter typed ahead, then stdin ends: the episode it opened holds nothing
    cmd = [sys.executable, "-m", "uvta.capture.cli", "--task", "t", "--sim", "--warmup", "0"]
    done = subprocess.run(
        [*cmd, "--out", str(tmp_path)], input="\n", capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    assert not list(tmp_path.rglob("*.mcap")), done.stderr
    assert "removed: it stopped after" in done.stderr


@pytest.mark.parametrize(
    "argv,said",
    [
        (["--holdout", "0"], "--holdout 0: must be at least 1"),
        (["--human-episodes", "-1"], "--human-episodes -1: must be at least 0"),
        (["--device", "gpu"], "--device gpu: not a torch device"),
        ([f"--device=cuda:{torch.cuda.device_count()}"], "CUDA GPU(s) here"),
    ],
)
def test_train_refuses_what_cannot_be_meant(
    argv: list[str], said: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["--archives", str(tmp_path), "--task", "t", "--out", str(tmp_path / "run")]
    assert training_cli.main([*base, "--config", "tiny", *argv]) == 2
    assert said in _one_line(capsys.readouterr().err, "uvta-train:")
    assert not (tmp_path / "run").exists()


def test_an_empty_config_says_it_trains_the_full_model(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    argv = ["--archives", str(tmp_path / "none"), "--config", str(empty), "--inspect"]
    training_cli.main([*argv, "--device", "cpu"])
    err = capsys.readouterr().err
    assert f"config {empty} is empty: training the full paper model" in err and "on cpu" in err


@pytest.mark.parametrize("grams", ["-5", "0", "nan"])
def test_fsr_calibration_refuses_a_weight_that_is_not_one(
    grams: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    episode = tmp_path / "fsr.mcap"
    _robot_episode(episode)  # any episode: the weight is refused before it is read
    argv = ["fsr", "--episode", str(episode), "--load-grams", grams]
    assert calibration_cli.main(argv) == 2
    assert f"--load-grams {float(grams)}" in _one_line(capsys.readouterr().err, "uvta-calibrate")


def _robot_episode(path: Path) -> bytes:
    options = RobotSimOptions(duration_s=0.5, camera_width=64, camera_height=48)
    meta = session_metadata(options, "t", path.stem, "tester", "2026-01-01T00:00:00+00:00")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_robot_episode(path, options, meta)
    return path.read_bytes()


def test_retarget_leaves_a_robot_episode_untouched(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "robot.mcap"
    before = hashlib.sha256(_robot_episode(path)).hexdigest()
    topics = set(open_episode(path).topics())
    assert retarget_archive.main([str(path), "--jobs", "1"]) == 0
    assert "left as is" in capsys.readouterr().out
    assert hashlib.sha256(path.read_bytes()).hexdigest() == before
    assert set(open_episode(path).topics()) == topics


@pytest.mark.parametrize(
    "argv,said",
    [
        (["--jobs", "0"], "--jobs 0: must be at least 1"),
        (["--urdf", "NOTES"], "give a URDF file"),
        (["--exo-model", "NOTES"], "exo model"),
    ],
)
def test_retarget_checks_its_inputs_before_starting_workers(
    argv: list[str], said: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    notes = tmp_path / "notes.txt"
    notes.write_text("not a model = of anything\n<")
    path = tmp_path / "robot.mcap"
    _robot_episode(path)
    argv = [a.replace("NOTES", str(notes)) for a in argv]
    assert retarget_archive.main([str(path), *argv]) == 2
    assert said in _one_line(capsys.readouterr().err, "uvta-retarget:")


def test_a_truncated_checkpoint_is_one_line_naming_it(tmp_path: Path) -> None:
    from uvta.training.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from uvta.training.config import load_config
    from uvta.training.normalizer import Normalizer

    state = {"w": torch.arange(4096, dtype=torch.float32)}
    ckpt = save_checkpoint(
        tmp_path / "epoch_0001", load_config("tiny"), Normalizer({}), {}, state, state, None
    )
    weights = ckpt / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])  # cut short
    with pytest.raises(CheckpointError, match=f"{ckpt}: cannot be read") as e:
        load_checkpoint(ckpt)
    assert "\n" not in str(e.value)
