"""uvta-retarget on real episode files: derived hand channels rebuilt, raw data untouched."""

from pathlib import Path

import numpy as np

from uvta.archive.reader import open_episode
from uvta.archive.topics import FINGERTIPS, SHARPA_JOINTS
from uvta.archive.writer import EpisodeWriter
from uvta.capture.messages import MessageBuilder
from uvta.capture.retarget_archive import main
from uvta.drivers.base import ExoReading, FsrReading, Sample
from uvta.hand import JOINT_LOWER, JOINT_UPPER
from uvta.sim.scene import Scene


def _episode(path: Path, seed: int) -> None:
    scene = Scene()
    builder = MessageBuilder(np.eye(4), np.eye(4))
    w = EpisodeWriter(path)
    w.add_metadata("uvta.session", {"task": "t", "episode_id": path.stem, "embodiment": "human"})
    t0 = 1_800_000_000_000_000_000 + seed
    for k in range(60):
        ns = t0 + k * 33_000_000
        for s in (
            Sample("exo", k, ns, ns, ExoReading(scene.joints(k / 30), np.zeros(22, np.uint16), 1)),
            Sample("fsr", k, ns, ns, FsrReading(scene.fsr_counts(k / 30))),
        ):
            for out in builder.build(s, ns):
                w.write(out.topic, out.message, ns, ns)
    w.close()


def test_retargets_every_encoder_sample_in_parallel(tmp_path: Path, capsys) -> None:
    arch = tmp_path / "archive" / "t" / "20261214"
    arch.mkdir(parents=True)
    for i in range(2):
        _episode(arch / f"ep{i}.mcap", i)
    before = [m.message.counts for m in open_episode(arch / "ep0.mcap").messages(["/tactile/fsr"])]
    assert main([str(tmp_path / "archive"), "--jobs", "2"]) == 0
    assert "[2/2]" in capsys.readouterr().out
    for i in range(2):
        ep = open_episode(arch / f"ep{i}.mcap")
        topics = ep.topics()
        assert topics[FINGERTIPS].count == topics["/exo/encoders"].count == 60
        assert topics[SHARPA_JOINTS].channel_metadata["derived"] == "true"
        assert "uvta.retarget" in ep.metadata and ep.session["episode_id"] == f"ep{i}"
        q = np.array([list(m.message.positions) for m in ep.messages([SHARPA_JOINTS])])
        assert q.shape == (60, 22)
        assert (q >= JOINT_LOWER - 1e-6).all() and (q <= JOINT_UPPER + 1e-6).all()
    after = [m.message.counts for m in open_episode(arch / "ep0.mcap").messages(["/tactile/fsr"])]
    assert after == before  # raw data copied unchanged
    # running again replaces the derived channels instead of doubling them
    assert main([str(arch / "ep0.mcap"), "--jobs", "1"]) == 0
    assert open_episode(arch / "ep0.mcap").topics()[SHARPA_JOINTS].count == 60
