"""uvta-calibrate fsr: rest levels, gain check with a known weight, dead and saturated taxels."""

from pathlib import Path

import numpy as np
import pytest

from uvta.archive.schema import FsrSample, set_time
from uvta.archive.topics import FSR
from uvta.archive.writer import EpisodeWriter
from uvta.calibration.cli import main
from uvta.calibration.fsr import CHANNEL_NAMES, GRAVITY, LoadStep, check_fsr
from uvta.rig_calibration import load_document

LOAD_N = 0.2 * GRAVITY  # a 200 g weight
DEAD, SATURATED, NOISY = 6, 13, 17  # index/proximal-radial, ring/distal-ulnar, little/distal-ulnar


def board(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel rest level and divider half-force (N) of a plausible glove."""
    rng = np.random.default_rng(seed)
    return rng.integers(40, 120, 20).astype(float), rng.uniform(4.0, 8.0, 20)


def counts(
    rest: np.ndarray, half: np.ndarray, force: np.ndarray, rng: np.random.Generator, n: int
) -> np.ndarray:
    """n frames of the board with `force` (20,) N on the taxels; dead and saturated faults."""
    span = 4095 - rest
    c = rest + span * force / (force + half) + rng.normal(0.0, 3.0, (n, 20))
    c[:, NOISY] += rng.normal(0.0, 40.0, n)
    c[:, DEAD] = rest[DEAD] + rng.normal(0.0, 3.0, n)  # never responds
    c[:, SATURATED] = 4095  # shorted
    return np.clip(np.rint(c), 0, 4095)


def pad_force(finger: int) -> np.ndarray:
    f = np.zeros(20)
    f[4 * finger : 4 * finger + 4] = LOAD_N / 4 * np.array([1.2, 1.0, 0.9, 0.9])
    return f


def test_check_finds_rest_gain_and_bad_taxels() -> None:
    rest, half = board(0)
    rng = np.random.default_rng(1)
    loads = [
        LoadStep(f"f{k}", k, LOAD_N, counts(rest, half, pad_force(k), rng, 300)) for k in range(5)
    ]
    res = check_fsr(counts(rest, half, np.zeros(20), rng, 300), loads)
    good = [c for c in range(20) if c not in (DEAD, SATURATED, NOISY)]
    assert np.abs(res.rest_level[good] - rest[good]).max() <= 1.0
    force = np.concatenate([pad_force(k)[4 * k : 4 * k + 4] for k in range(5)])
    true_gain = (4095 - rest) * force / (force + half) / LOAD_N  # counts per newton at this load
    np.testing.assert_allclose(res.gain[good], true_gain[good], rtol=0.02)
    assert res.flags[CHANNEL_NAMES[DEAD]] == ["dead"]
    assert res.flags[CHANNEL_NAMES[SATURATED]] == ["saturated"]
    assert res.flags[CHANNEL_NAMES[NOISY]] == ["noisy"]
    assert set(res.flags) == {CHANNEL_NAMES[c] for c in (DEAD, SATURATED, NOISY)}
    assert res.bad_channels == [CHANNEL_NAMES[DEAD], CHANNEL_NAMES[SATURATED]]


def test_unloaded_pads_are_marked_not_loaded() -> None:
    rest, half = board(2)
    rng = np.random.default_rng(3)
    res = check_fsr(
        counts(rest, half, np.zeros(20), rng, 100),
        [LoadStep("thumb", 0, LOAD_N, counts(rest, half, pad_force(0), rng, 100))],
    )
    assert all("not loaded" in res.flags[CHANNEL_NAMES[c]] for c in range(4, 20))
    assert not any("not loaded" in res.flags.get(CHANNEL_NAMES[c], []) for c in range(4))


def write_fsr_episode(path: Path, windows: dict[str, float]) -> None:
    """/tactile/fsr at 200 Hz: rest, then the weight on each pad for 2 s from its start."""
    rest, half = board(4)
    rng = np.random.default_rng(5)
    fingers = ["thumb", "index", "middle", "ring", "little"]
    w = EpisodeWriter(path)
    w.add_metadata("uvta.session", {"task": "calibration", "embodiment": "human"})
    t0 = 1_767_225_600_000_000_000
    for k in range(2400):
        t = k / 200
        on = [n for n, s in windows.items() if s <= t < s + 2.0 and n != "rest"]
        force = pad_force(fingers.index(on[0])) if on else np.zeros(20)
        c = counts(rest, half, force, rng, 1)[0]
        m = FsrSample(seq=k, device_time_ns=k * 5_000_000, counts=[int(x) for x in c])
        set_time(m.timestamp, t0 + k * 5_000_000)
        w.write(FSR, m, t0 + k * 5_000_000, t0 + k * 5_000_000)
    w.close()


def test_cli_from_an_episode(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    windows = {"rest": 0.5, "thumb": 3.0, "index": 5.0, "middle": 7.0, "ring": 9.0, "little": 11.0}
    write_fsr_episode(tmp_path / "fsr.mcap", windows)
    at = [f"--at={n}={s + 0.5}:{s + 1.5}" for n, s in windows.items()]
    rig = tmp_path / "rig.json"
    assert (
        main(["--rig-calibration", str(rig), "fsr", "--episode", str(tmp_path / "fsr.mcap"), *at])
        == 0
    )
    out = capsys.readouterr().out
    assert "dead or saturated taxels: index/proximal-radial, ring/distal-ulnar" in out
    section = load_document(rig)["sections"]["fsr"]
    assert section["flags"][CHANNEL_NAMES[DEAD]] == ["dead"]
    assert len(section["rest_level"]) == 20 and section["loads"][0]["load_n"] == pytest.approx(
        LOAD_N
    )


def test_cli_missing_window_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    write_fsr_episode(tmp_path / "fsr.mcap", {"rest": 0.5})
    rc = main(
        [
            "--rig-calibration",
            str(tmp_path / "r.json"),
            "fsr",
            "--episode",
            str(tmp_path / "fsr.mcap"),
            "--at",
            "rest=1",
            "--fingers",
            "thumb",
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no --at thumb=SECONDS" in err[0]
