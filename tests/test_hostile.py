"""What a hostile (or merely new) user types, as a table: every command answers one line on
stderr, never a traceback, exits with the code it should, and leaves every file that existed
before byte for byte as it was."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from uvta.calibration import cli as calibrate
from uvta.capture import cli as capture
from uvta.capture import retarget_archive as retarget
from uvta.capture.out_lock import lock_out
from uvta.sim import evaluate
from uvta.sim.robot_episodes import RobotSimOptions, session_metadata, write_robot_episode
from uvta.training import cli as train
from uvta.training import export_cli as export
from uvta.training import score
from uvta.workers import pool_size

ROOT_USER = hasattr(os, "geteuid") and os.geteuid() == 0  # root writes read-only files too
Main = Callable[[list[str]], int]


def _episode(path: Path) -> Path:
    """A real (small) robot episode, read back by the real reader where it matters."""
    options = RobotSimOptions(duration_s=0.5, camera_width=64, camera_height=48)
    meta = session_metadata(options, "t", path.stem, "tester", "2026-01-01T00:00:00+00:00")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_robot_episode(path, options, meta)
    return path


@pytest.fixture(scope="module")
def episode_bytes(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    return _episode(tmp_path_factory.mktemp("ep") / "ep.mcap").read_bytes()


@pytest.fixture
def ws(tmp_path: Path, episode_bytes: bytes) -> Path:
    """A user's folder: episodes, a finished run, results they would hate to lose."""
    (tmp_path / "archive" / "t").mkdir(parents=True)
    (tmp_path / "archive" / "t" / "ep.mcap").write_bytes(episode_bytes)
    (tmp_path / "ep.mcap").write_bytes(episode_bytes)
    (tmp_path / "other.mcap").write_bytes(episode_bytes)
    (tmp_path / "result.json").write_text('{"kept": true}\n')
    (tmp_path / "rig.json").write_text("{}\n")
    (tmp_path / "random.json").write_bytes(bytes(range(256)) * 8)
    (tmp_path / "ee.json").write_text(json.dumps({"ee_T_camera": torch.eye(4).tolist()}))
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "train_log.jsonl").write_text('{"epoch": 1}\n')
    (run / "checkpoints" / "epoch_0001.txt").write_text("weights\n")
    (tmp_path / "views").mkdir()
    (tmp_path / "policy").mkdir()  # trained on ep.mcap's 64x48 camera (its manifest says so)
    rows = [{"embodiment": "robot", "source": str(tmp_path / "ep.mcap"), "split": "train"}]
    (tmp_path / "policy" / "manifest.json").write_text(json.dumps({"episodes": rows}))
    (tmp_path / "rollouts.csv").write_text(
        "task,rollout,milestones\nliquid_transfer,0,contact;draw\nliquid_transfer,1,\n"
    )
    return tmp_path


def _hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != ".uvta-capture.lock"
    }


EXO = ["exo", "--episode", "ep.mcap", "--at", "flat=0", "--at", "fist=1"]
EXTR = ["extrinsics", "--episode", "ep.mcap", "--robot-camera-to-ee", "ee.json"]
EVAL = ["--policy", "run"]
TRAIN = ["--archives", "archive", "--task", "t", "--config", "tiny"]
EXPORT = ["lerobot", "--archives", "archive", "--task", "t"]

# (name, main, argv, exit code, words the one line says)
CASES: list[tuple[str, Main, list[str], int, str]] = [
    ("exo-toml onto an episode", calibrate.main, [*EXO, "--exo-toml", "other.mcap"], 2,
     "is an MCAP episode"),
    ("exo-toml onto an episode, forced", calibrate.main,
     [*EXO, "--exo-toml", "other.mcap", "--force"], 2, "never replaces an episode"),
    ("exo-toml onto a file", calibrate.main, [*EXO, "--exo-toml", "result.json"], 2,
     "pass --force"),
    ("extrinsics --out onto an episode", calibrate.main, [*EXTR, "--out", "other.mcap"], 2,
     "is an MCAP episode"),
    ("extrinsics --out onto its input", calibrate.main, [*EXTR, "--out", "ep.mcap", "--force"],
     2, "input of this command"),
    ("extrinsics --out onto a file", calibrate.main, [*EXTR, "--out", "result.json"], 2,
     "exists"),
    ("intrinsics --out onto a file", calibrate.main,
     ["intrinsics", "--images", "views", "--out", "result.json"], 2, "exists"),
    ("rig calibration is an episode", calibrate.main,
     ["--rig-calibration", "other.mcap", *EXTR], 2, "is an MCAP episode"),
    ("rig calibration is a folder", calibrate.main, ["--rig-calibration", "views", *EXTR], 2,
     "is a folder"),
    ("random-bytes robot camera", calibrate.main,
     ["extrinsics", "--episode", "ep.mcap", "--robot-camera-to-ee", "random.json"], 2,
     "not a text file"),
    ("load-grams 1e30", calibrate.main,
     ["fsr", "--episode", "ep.mcap", "--load-grams", "1e30"], 2, "--load-grams"),
    ("max-rms nan", calibrate.main,
     ["intrinsics", "--images", "views", "--max-rms", "nan"], 2, "--max-rms nan"),
    ("max-speed -1", calibrate.main, [*EXTR, "--max-speed", "-1"], 2, "--max-speed -1"),
    ("seconds -2", calibrate.main, [*EXO, "--seconds", "-2"], 2, "--seconds -2"),
    ("reversed --at", calibrate.main, ["exo", "--episode", "ep.mcap", "--at", "flat=5:1"], 2,
     "END after START"),
    ("unknown --at step", calibrate.main,
     ["exo", "--episode", "ep.mcap", "--poses", "flat,fist", "--at", "flat=1", "--at",
      "fist=2", "--at", "flatt=3"], 2, "not a step here"),
    ("every missing --at at once", calibrate.main, ["exo", "--episode", "ep.mcap"], 2,
     "--at flat=SECONDS --at fist=SECONDS --at spread=SECONDS --at thumb_in=SECONDS"),
    ("sim-views into a full folder", calibrate.main, ["sim-views", "run"], 2, "not empty"),
    ("sim-episode onto an episode", calibrate.main, ["sim-episode", "other.mcap"], 2,
     "MCAP episode"),
    ("eval --seed -1", evaluate.main, [*EVAL, "--seed", "-1"], 2, "--seed -1"),
    ("eval --duration nan", evaluate.main, [*EVAL, "--duration", "nan"], 2, "--duration nan"),
    ("eval --execute-steps 0", evaluate.main, [*EVAL, "--execute-steps", "0"], 2,
     "--execute-steps 0"),
    ("eval --execute-steps 17", evaluate.main, [*EVAL, "--execute-steps", "17"], 2,
     "--execute-steps 17"),
    ("eval --camera 0x0", evaluate.main, [*EVAL, "--camera", "0x0"], 2, "--camera 0x0"),
    ("eval --camera 20000x20000", evaluate.main, [*EVAL, "--camera", "20000x20000"], 2,
     "4096"),
    ("eval --camera nonsense", evaluate.main, [*EVAL, "--camera", "big"], 2, "WIDTHxHEIGHT"),
    ("eval camera unlike the policy's", evaluate.main, ["--policy", "policy"], 2,
     "trained on 64x48 images; pass --camera 64x48"),
    ("eval no such policy", evaluate.main, ["--policy", "nope"], 2, "no such folder"),
    ("eval --out is a file", evaluate.main, [*EVAL, "--out", "result.json"], 2, "is a file"),
    ("capture --sim --seed -1", capture.main, ["--task", "t", "--sim", "--seed", "-1",
     "--out", "caps"], 2, "--seed -1"),
    ("capture --robot --seed -4", capture.main, ["--task", "t", "--sim", "--robot", "--seed",
     "-4", "--out", "caps"], 2, "--seed -4"),
    ("export --image-size 100000", export.main,
     [*EXPORT, "--out", "ds", "--image-size", "100000"], 2, "--image-size 100000"),
    ("export into the archives", export.main, [*EXPORT, "--out", "archive", "--force"], 2,
     "--out archive"),
    ("train --out onto a run", train.main, [*TRAIN, "--out", "run"], 2, "--resume"),
    ("train --out is a file", train.main, [*TRAIN, "--out", "result.json"], 2, "is a file"),
    ("train --out is the archive", train.main, [*TRAIN, "--out", "archive/t"], 2,
     "--archives"),
    ("retarget --jobs 0", retarget.main, ["ep.mcap", "--jobs", "0"], 2, "--jobs 0"),
    ("score the cup task's table", score.main, ["rollouts.csv"], 0, ""),
    ("score: unknown --tasks", score.main, ["rollouts.csv", "--tasks", "cup"], 2,
     "unknown task"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("name", "main", "argv", "code", "words"), CASES, ids=[c[0] for c in CASES]
)
def test_hostile_command(
    name: str, main: Main, argv: list[str], code: int, words: str, ws: Path,
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    monkeypatch.chdir(ws)
    before = _hashes(ws)
    assert main(list(argv)) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    if code:
        lines = err.strip().splitlines()
        assert len(lines) == 1, err
        assert words in lines[0], lines[0]
    after = _hashes(ws)
    assert {k: after.get(k) for k in before} == before, "a file that existed was changed"


def test_eval_without_a_gpu_is_one_line(
    ws: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU: --device cuda is valid here")
    monkeypatch.chdir(ws)
    assert evaluate.main([*EVAL, "--device", "cuda"]) == 2
    assert "CUDA GPU(s)" in capsys.readouterr().err


def test_train_refuses_a_config_the_machine_cannot_hold(
    ws: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from uvta.training import memory

    monkeypatch.chdir(ws)
    monkeypatch.setattr(memory, "available_bytes", lambda device: 8e9)  # an 8 GB machine
    before = _hashes(ws)
    assert train.main(["--archives", "archive", "--task", "t", "--out", "new"]) == 2
    line = capsys.readouterr().err.strip()
    assert "\n" not in line and "--config full: needs about" in line and "--config cpu" in line
    assert _hashes(ws) == before


@pytest.mark.skipif(ROOT_USER, reason="root may write read-only files and folders")
@pytest.mark.parametrize(
    ("main", "argv", "words"),
    [
        (calibrate.main, ["--rig-calibration", "ro/rig.json", *EXTR], "read-only"),
        (evaluate.main, [*EVAL, "--out", "ro/eval"], "cannot write"),
        (retarget.main, ["ro/ep.mcap"], "read-only folder"),
    ],
)
def test_read_only_outputs_are_one_line_before_any_work(
    main: Main, argv: list[str], words: str, ws: Path, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    monkeypatch.chdir(ws)
    ro = ws / "ro"
    ro.mkdir()
    (ro / "rig.json").write_text("{}\n")
    (ro / "ep.mcap").write_bytes((ws / "ep.mcap").read_bytes())
    (ro / "rig.json").chmod(0o444)
    ro.chmod(0o555)
    try:
        before = _hashes(ws)
        assert main(argv) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and words in lines[0], lines
        assert _hashes(ws) == before
    finally:
        ro.chmod(0o755)


def test_a_second_capture_into_the_same_out_is_refused_naming_the_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "caps"
    out.mkdir()
    held = lock_out(out)  # the first capture, recording
    try:
        argv = ["--task", "t", "--sim", "--episodes", "1", "--duration", "1", "--out", str(out)]
        assert capture.main(argv) == 2
        line = capsys.readouterr().err.strip()
        assert "\n" not in line and f"uvta-capture pid {os.getpid()}" in line
    finally:
        held.close()
    assert lock_out(out) is not None  # released with the first: the next one may record


def test_jobs_are_bounded_by_files_and_cpus() -> None:
    cpus = len(os.sched_getaffinity(0))
    assert pool_size(100_000, 1) == 1
    assert pool_size(100_000, 10_000) == cpus
    assert pool_size(None, 3) == min(3, cpus)


def _interrupt(argv: list[str], cwd: Path, wait_for: str, timeout: float = 60.0) -> tuple:
    """Start a command, send SIGINT once it printed `wait_for`; (rc, stderr, seconds)."""
    proc = subprocess.Popen([sys.executable, "-c", argv[0], *argv[1:]], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    t0 = time.monotonic()
    assert proc.stdout is not None
    for line in proc.stdout:
        if wait_for in line or time.monotonic() - t0 > timeout:
            break
    sent = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    return proc.returncode, err, time.monotonic() - sent


def _human_episode(path: Path, frames: int) -> None:
    """An episode with exoskeleton encoders (something to retarget), as the recorder writes."""
    import numpy as np

    from uvta.archive.writer import EpisodeWriter
    from uvta.capture.messages import MessageBuilder
    from uvta.drivers.base import ExoReading, Sample
    from uvta.sim.scene import Scene

    scene, builder, w = Scene(), MessageBuilder(np.eye(4), np.eye(4)), EpisodeWriter(path)
    w.add_metadata("uvta.session", {"task": "t", "episode_id": path.stem, "embodiment": "human"})
    for k in range(frames):
        ns = 1_800_000_000_000_000_000 + k * 33_000_000
        reading = ExoReading(scene.joints(k / 30), np.zeros(22, np.uint16), 1)
        for out in builder.build(Sample("exo", k, ns, ns, reading), ns):
            w.write(out.topic, out.message, ns, ns)
    w.close()


@pytest.mark.timeout(300)
def test_ctrl_c_stops_retarget_in_one_line_keeping_finished_files(
    tmp_path: Path, stop_deadline: float
) -> None:
    from uvta.archive.reader import open_episode
    from uvta.archive.topics import FINGERTIPS

    files = [tmp_path / f"h{i}.mcap" for i in range(3)]
    for f in files:
        _human_episode(f, 60)
    before = {f: f.read_bytes() for f in files}
    code = (
        "import sys; from uvta.capture.retarget_archive import main; sys.exit(main(sys.argv[1:]))"
    )
    rc, err, took = _interrupt([code, *map(str, files), "--jobs", "1"], tmp_path, "[1/3]")
    assert "Traceback" not in err, err
    assert rc == 130 and len(err.strip().splitlines()) == 1 and "stopped" in err, err
    assert took < stop_deadline, took
    done = [f for f in files if f.read_bytes() != before[f]]
    assert done, "the file finished before the signal was kept"
    for f in files:  # every file whole: retargeted, or exactly as it was
        if f in done:
            assert FINGERTIPS in open_episode(f).topics()
    assert not list(tmp_path.glob("*.retargeting"))


def test_a_stored_verdict_names_the_copy_the_user_gave(tmp_path: Path, episode_bytes: bytes):
    from uvta.archive.reader import ArchiveError
    from uvta.training.cache import EpisodeCache

    first, copy = tmp_path / "a" / "ep.mcap", tmp_path / "b" / "ep.mcap"
    for p in (first, copy):
        p.parent.mkdir()
        p.write_bytes(episode_bytes[: len(episode_bytes) // 2])  # the same truncated bytes
    cache = EpisodeCache(tmp_path / "cache", image_size=32)
    with pytest.raises(ArchiveError) as e:
        cache.load(first)
    assert str(first) in str(e.value)
    with pytest.raises(ArchiveError) as e:  # remembered by content: not read again
        cache.load(copy)
    assert str(copy) in str(e.value) and str(first) not in str(e.value)


def test_fault_windows_lie_inside_the_episode() -> None:
    from uvta.capture.faults import FaultWindow
    from uvta.capture.summary import clip_windows

    before = FaultWindow(1, "fsr", "samples", start_ns=0, end_ns=4_000, lost=7)
    after = FaultWindow(2, "exo", "device", start_ns=9_000, end_ns=12_000)
    inside = FaultWindow(3, "exo", "samples", start_ns=2_000, end_ns=3_000, lost=1)
    got = clip_windows([before, after, inside], 1_000, 8_000)
    assert [(w.start_ns, w.end_ns) for w in got] == [(1_000, 4_000), (8_000, 8_000),
                                                     (2_000, 3_000)]  # fmt: skip
    assert [w.lost for w in got] == [7, 0, 1]  # what was lost is still counted


def test_sim_calibration_inputs_need_no_hardware(tmp_path: Path) -> None:
    from uvta.archive.reader import open_episode
    from uvta.archive.topics import CAMERA_IMAGE

    views, board = tmp_path / "views", tmp_path / "board.mcap"
    assert calibrate.main(["sim-views", str(views), "--views", "4", "--size", "320x240"]) == 0
    assert len(list(views.iterdir())) == 8  # 4 good, 2 blurred, 2 partial
    assert calibrate.main(["sim-episode", str(board), "--viewpoints", "4"]) == 0
    assert open_episode(board).topics()[CAMERA_IMAGE].count > 0
    ee = json.loads((tmp_path / "ee_T_camera.json").read_text())["ee_T_camera"]
    assert len(ee) == 4 and ee[3] == [0.0, 0.0, 0.0, 1.0]
    assert calibrate.main(["sim-episode", str(board)]) == 2  # never over an episode
