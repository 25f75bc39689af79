"""uvta-calibrate exo: encoder zeros and directions from reference poses, live and recorded."""

from pathlib import Path

import numpy as np
import pytest

from uvta.archive.schema import ExoSample, set_time
from uvta.archive.topics import EXO
from uvta.archive.writer import EpisodeWriter
from uvta.calibration.cli import main
from uvta.calibration.devices import exo_guide
from uvta.calibration.exo import REFERENCE_POSES, hold_angles, solve_exo
from uvta.calibration.guide import DeviceSource
from uvta.drivers.exo import ExoConfig, ExoDriver
from uvta.drivers.exo_codec import ExoCalibration
from uvta.hand import JOINT_NAMES
from uvta.rig_calibration import CalibrationError, load_document, update_section
from uvta.sim.exo_emulator import EmulatorConfig, EncoderNodes

POSES = {p.name: p.angles for p in REFERENCE_POSES}


def mounted(seed: int) -> ExoCalibration:
    """How a glove's encoders happen to sit: zeros and directions to be found."""
    rng = np.random.default_rng(seed)
    return ExoCalibration(zero=rng.uniform(-1.2, 1.2, 22), direction=rng.choice([-1.0, 1.0], 22))


def held_counts(
    cal: ExoCalibration, q: np.ndarray, rng: np.random.Generator, n: int = 200
) -> np.ndarray:
    """n encoder readings of a hand holding q (its own error ~1 deg), with +-1 count noise."""
    hand = q + rng.normal(0.0, 0.015, 22)
    counts = cal.counts(hand).astype(np.int64)
    return (counts + rng.integers(-1, 2, (n, 22))) % 16384


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_zero_and_direction(seed: int) -> None:
    truth, rng = mounted(seed), np.random.default_rng(seed + 10)
    measured = {name: hold_angles(held_counts(truth, q, rng))[0] for name, q in POSES.items()}
    res = solve_exo(measured)
    assert res.determined.all()
    np.testing.assert_array_equal(res.direction, truth.direction)
    assert np.abs(res.zero - truth.zero).max() < 0.03
    # read through the driver's own formula, every pose comes out as its target
    for name, q in POSES.items():
        angles = res.calibration().angles(held_counts(truth, q, rng)[0])
        assert np.abs(angles - q).max() < 0.06, name
    assert not res.warnings


def test_joints_the_poses_do_not_move_keep_the_prior() -> None:
    truth, rng = mounted(3), np.random.default_rng(4)
    measured = {n: hold_angles(held_counts(truth, POSES[n], rng))[0] for n in ("flat", "fist")}
    prior = -np.ones(22)
    res = solve_exo(measured, prior_direction=prior)
    aa = [JOINT_NAMES.index(n) for n in ("index_MCP_AA", "middle_MCP_AA", "thumb_MCP_AA")]
    assert not res.determined[aa].any()
    assert (res.direction[aa] == -1).all()
    assert "index_MCP_AA" in res.warnings[-1]


def test_encoder_wrapping_inside_the_range_is_flagged() -> None:
    truth = mounted(5)
    j = JOINT_NAMES.index("index_PIP")
    truth.zero[j], truth.direction[j] = 2.5, 1.0  # raw reaches 2.5 + 1.75 rad > pi
    rng = np.random.default_rng(6)
    measured = {name: hold_angles(held_counts(truth, q, rng))[0] for name, q in POSES.items()}
    res = solve_exo(measured)
    assert any(w.startswith("index_PIP: the encoder wraps") for w in res.warnings)


class HeldHand:
    """Stands in for the scene in the emulated nodes: the pose the operator holds right now."""

    def __init__(self) -> None:
        self.q = np.zeros(22)
        self.shaking = False

    def joints(self, t: float) -> np.ndarray:
        return self.q + (0.2 * np.sin(40 * t) if self.shaking else 0.0)


def test_guide_over_a_live_can_bus_with_scripted_operator() -> None:
    truth = mounted(7)
    channel = f"exo-cal-{id(truth)}"
    nodes = EncoderNodes.on_virtual(channel, EmulatorConfig(calibration=truth))
    hand = HeldHand()
    nodes.nodes._scene = hand  # the emulator reads joints(t) from its scene
    prompts, said = [], []

    def operator(prompt: str) -> str:
        prompts.append(prompt)
        name = prompt.split("] ")[1].split(":")[0]
        hand.q = POSES[name]
        # shake during the first "fist" recording: the guide must ask again
        hand.shaking = name == "fist" and sum(name in p for p in prompts) == 1
        return ""

    nodes.start()
    source = DeviceSource(
        ExoDriver(ExoConfig(interface="virtual", channel=channel, rate_hz=200)),
        lambda p: np.asarray(p.counts, dtype=np.int64),
    )
    try:
        measured = exo_guide(source, list(POSES), 0.3, 2.0, ask=operator, say=said.append)
    finally:
        source.close()
        nodes.stop()
    assert len(prompts) == len(POSES) + 1
    assert any("fist: the hand moved" in s for s in said)
    res = solve_exo(measured)
    np.testing.assert_array_equal(res.direction, truth.direction)
    assert np.abs(res.zero - truth.zero).max() < 0.003  # the emulated hand holds still exactly


def write_exo_episode(path: Path, truth: ExoCalibration, windows: dict[str, float]) -> None:
    """/exo/encoders at 100 Hz: each pose held for 2 s from its start, moving in between."""
    rng = np.random.default_rng(8)
    w = EpisodeWriter(path)
    w.add_metadata("uvta.session", {"task": "calibration", "embodiment": "human"})
    t0 = 1_767_225_600_000_000_000
    for k in range(1000):
        t = k / 100
        current = [n for n, s in windows.items() if s <= t < s + 2.0]
        q = POSES[current[0]] if current else rng.uniform(0, 1, 22)
        counts = held_counts(truth, q, rng, n=1)[0] if current else truth.counts(q)
        m = ExoSample(
            seq=k,
            device_time_ns=0,
            sync_counter=k % 240 + 1,
            angles=[0.0] * 22,
            counts=[int(c) for c in counts],
        )
        set_time(m.timestamp, t0 + k * 10_000_000)
        w.write(EXO, m, t0 + k * 10_000_000, t0 + k * 10_000_000)
    w.close()


def test_cli_from_an_episode_writes_the_section_and_the_driver_toml(tmp_path: Path) -> None:
    truth = mounted(9)
    windows = {"flat": 0.5, "fist": 3.0, "spread": 5.5, "thumb_in": 8.0}
    write_exo_episode(tmp_path / "exo.mcap", truth, windows)
    rig = tmp_path / "rig.json"
    update_section(rig, "fsr", {"rest_level": [1.0] * 20}, "earlier")
    at = [f"--at={n}={s + 0.5}" for n, s in windows.items()]
    rc = main(
        [
            "--rig-calibration",
            str(rig),
            "exo",
            "--episode",
            str(tmp_path / "exo.mcap"),
            *at,
            "--seconds",
            "1",
            "--exo-toml",
            str(tmp_path / "exo.toml"),
        ]
    )
    assert rc == 0
    doc = load_document(rig)
    assert set(doc["sections"]) == {"fsr", "exo"}  # the other section is kept
    assert doc["sections"]["exo"]["direction"] == [int(d) for d in truth.direction]
    loaded = ExoCalibration.load(tmp_path / "exo.toml")
    assert np.abs(loaded.zero - truth.zero).max() < 0.03
    assert "exo.mcap sha256:" in doc["inputs"]["exo"]


def test_cli_episode_window_while_moving_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    truth = mounted(10)
    write_exo_episode(tmp_path / "exo.mcap", truth, {"flat": 0.5, "fist": 3.0})
    rc = main(
        [
            "--rig-calibration",
            str(tmp_path / "rig.json"),
            "exo",
            "--episode",
            str(tmp_path / "exo.mcap"),
            "--poses",
            "flat,fist",
            "--at",
            "flat=1",
            "--at",
            "fist=6",
            "--seconds",
            "1",
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "fist: the hand moved" in err[0]


def test_scripted_quit_stops_before_recording() -> None:
    class Never:
        interactive = True

        def capture(self, step: str, seconds: float) -> np.ndarray:
            raise AssertionError("nothing is recorded after q")

    with pytest.raises(CalibrationError, match="operator's request"):
        exo_guide(Never(), ["flat"], 1.0, 2.0, ask=lambda p: "q", say=lambda s: None)


def test_cli_refuses_a_fit_beyond_max_fit_unless_accepted(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    truth = mounted(11)
    windows = {"flat": 0.5, "fist": 3.0, "spread": 5.5, "thumb_in": 8.0}
    write_exo_episode(tmp_path / "exo.mcap", truth, windows)
    rig, toml = tmp_path / "rig.json", tmp_path / "exo.toml"
    argv = ["--rig-calibration", str(rig), "exo", "--episode", str(tmp_path / "exo.mcap"),
            *[f"--at={n}={s + 0.5}" for n, s in windows.items()], "--seconds", "1",
            "--exo-toml", str(toml), "--max-fit", "0.001"]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "above --max-fit 0.001" in err[0] and "--accept-fit" in err[0]
    assert not rig.exists() and not toml.exists()
    assert main([*argv, "--accept-fit"]) == 0
    assert "exo" in load_document(rig)["sections"] and toml.is_file()
    capsys.readouterr()
    assert main([*argv, "--accept-fit"]) == 2  # the TOML now exists: replaced only with --force
    assert "pass --force" in capsys.readouterr().err
    assert main([*argv, "--accept-fit", "--force"]) == 0
