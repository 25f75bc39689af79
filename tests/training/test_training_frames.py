"""Episodes -> 30 Hz training frames: grid, resampling, baselines, actions, padding, gaps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from uvta.archive.layout import find_episodes
from uvta.archive.reader import open_episode
from uvta.archive.topics import ROBOT_HAND_COMMAND, robot_deformation_topic
from uvta.training.frames import EpisodeFrames, FrameConfig, episode_frames
from uvta.training.rotation import anchor_targets
from uvta.training.streams import EpisodeStreams, Stream, read_streams

# Recording the simulated human episode and training take minutes on a busy 2-core machine.
pytestmark = pytest.mark.timeout(900)

STEP_NS = 1e9 / 30
# The recordings come from the real drivers on a shared test machine, where a busy moment can
# delay a stream by a few frames; the archive tests accept that, the synthetic ones test the
# default threshold exactly.
TOLERANT = FrameConfig(max_gap_s=0.5)


def _frames(path: Path) -> tuple[EpisodeStreams, EpisodeFrames]:
    s = read_streams(path)
    return s, episode_frames(s, TOLERANT)


def test_robot_archive_follows_the_contract(robot_dir: Path) -> None:
    ep = open_episode(find_episodes(robot_dir)[0])
    assert ep.session["embodiment"] == "robot"
    topics = ep.topics()
    assert topics[ROBOT_HAND_COMMAND].schema == "uvta.SharpaJoints"
    for f in ("thumb", "index", "middle", "ring", "little"):
        assert topics[robot_deformation_topic(f)].schema == "foxglove.RawImage"
    msg = next(ep.messages([robot_deformation_topic("thumb")])).message
    assert (msg.encoding, msg.width, msg.height, len(msg.data)) == ("mono8", 40, 48, 40 * 48)


@pytest.mark.parametrize("which", ["human", "robot"])
def test_frames_lie_on_a_30hz_grid_with_nearest_images(
    which: str, human_dir: Path, robot_dir: Path
) -> None:
    path = find_episodes(human_dir if which == "human" else robot_dir)[0]
    s, fr = _frames(path)
    assert fr.spans and fr.frames > 60
    for span in fr.spans:
        assert np.abs(np.diff(span.times_ns) - STEP_NS).max() <= 1
        # the nearest image: no other image is closer to the frame time
        img_t = s.image_times_ns[span.image_index]
        assert np.array_equal(span.image_offset_ns, img_t - span.times_ns)
        for t, off in zip(span.times_ns[::7], span.image_offset_ns[::7], strict=True):
            assert abs(off) == np.abs(s.image_times_ns - t).min()


def test_human_tactile_baseline_is_the_mean_of_the_first_five_frames(human_dir: Path) -> None:
    s, fr = _frames(find_episodes(human_dir)[0])
    grid = fr.spans[0].times_ns[:5]
    raw = np.stack([np.interp(grid, s.tactile.times_ns, s.tactile.values[:, i])
                    for i in range(20)], axis=1)  # fmt: skip
    assert np.allclose(fr.baseline, raw.mean(0), atol=1e-3)
    assert np.allclose(fr.spans[0].tactile[:5].mean(0), 0.0, atol=1e-3)
    # the simulated episode starts before the reach: an untouched hand, near the rest counts
    assert fr.baseline.max() < 200


def test_robot_tactile_baseline_is_the_first_frame(robot_dir: Path) -> None:
    _, fr = _frames(find_episodes(robot_dir)[0])
    assert np.array_equal(fr.spans[0].tactile[0], np.zeros(20, np.float32))
    assert fr.spans[0].tactile.max() > 10  # the grasp shows up against that baseline


def test_human_actions_are_the_next_state_relative_to_the_chunk_start(human_dir: Path) -> None:
    _, fr = _frames(find_episodes(human_dir)[0])
    sp = max(fr.spans, key=lambda s: len(s.times_ns))
    n = len(sp.times_ns)
    assert n > 40
    for t in (0, n // 3, n - 17):
        a = sp.action[t].astype(np.float64)
        assert np.allclose(a[:, 9:], sp.joints[t + 1 : t + 17])
        back = anchor_targets(sp.wrist[t], a[:, :9])
        assert np.abs(back - sp.wrist[t + 1 : t + 17]).max() < 1e-6


def test_robot_actions_are_the_recorded_commands(robot_dir: Path) -> None:
    s, fr = _frames(find_episodes(robot_dir)[0])
    sp = fr.spans[0]
    assert s.joints_command is not None and s.wrist_command is not None
    cmd = np.stack([np.interp(sp.times_ns, s.joints_command.times_ns, s.joints_command.values[:, j])
                    for j in range(22)], axis=1)  # fmt: skip
    assert np.allclose(sp.action[:, 0, 9:], cmd, atol=1e-5)
    assert np.allclose(sp.action[10, 5, 9:], cmd[15], atol=1e-5)
    # the state lags the command: the first action step is a real move, not the identity
    assert np.abs(sp.action[:, 0, 9:] - sp.joints).max() > 1e-3


def test_chunks_past_the_end_are_padded_and_masked(human_dir: Path, robot_dir: Path) -> None:
    for path, targets_short in ((find_episodes(human_dir)[0], 1), (find_episodes(robot_dir)[0], 0)):
        _, fr = _frames(path)
        sp = fr.spans[-1]
        n = len(sp.times_ns)
        last = n - 1 - targets_short  # last frame whose next target exists
        assert sp.action_mask[: n - 16 - targets_short].all()
        assert sp.action_mask[last].sum() == 1 and not sp.action_mask[last + 1 :].any()
        assert np.array_equal(sp.action[last, 1:], np.repeat(sp.action[last, :1], 15, 0))
        assert sp.tactile_mask[n - 2].sum() == 1 and not sp.tactile_mask[n - 1].any()
        assert np.array_equal(sp.tactile_target[n - 3, 2:], np.repeat(sp.tactile[None, -1], 14, 0))


def _synthetic(gap_at_s: float | None, seconds: float = 4.0) -> EpisodeStreams:
    """Human-like streams with exactly known values (linear ramps)."""
    t0 = 1_700_000_000_000_000_000

    def stream(rate: float, dims: tuple[int, ...], fill: float) -> Stream:
        t = np.arange(0.0, seconds, 1.0 / rate)
        if gap_at_s is not None and rate > 500:  # a 0.3 s dropout of the touch stream
            t = t[(t < gap_at_s) | (t > gap_at_s + 0.3)]
        v = np.ones((len(t), *dims)) * fill + t.reshape(-1, *[1] * len(dims))
        return Stream((t0 + t * 1e9).astype(np.int64), v)

    wrist = stream(250, (4, 4), 0.0)
    wrist.values[:] = np.eye(4)
    wrist.values[:, 0, 3] = (wrist.times_ns - t0) / 1e9  # 1 m/s along x
    cam = stream(30, (1,), 0.0)
    return EpisodeStreams(Path("synthetic.mcap"), "human", "t", "e", [b""] * len(cam.times_ns),
                          cam.times_ns, stream(1000, (20,), 100.0), wrist,
                          stream(100, (22,), 0.5))  # fmt: skip


def test_linear_streams_resample_exactly() -> None:
    fr = episode_frames(_synthetic(None), FrameConfig())
    sp = fr.spans[0]
    secs = (sp.times_ns - 1_700_000_000_000_000_000) / 1e9
    assert np.allclose(sp.joints[:, 0], 0.5 + secs, atol=1e-5)
    assert np.allclose(sp.wrist[:, 0, 3], secs, atol=1e-9)
    real = sp.action_mask[:, 3]
    assert np.allclose(sp.action[real, 0, 0], 1.0 / 30, atol=1e-6)  # next state: 1/30 m ahead
    assert np.allclose(sp.action[real, 3, 0], 4.0 / 30, atol=1e-6)  # step k: (k+1)/30 m


def test_a_gap_longer_than_the_threshold_cuts_the_episode() -> None:
    fr = episode_frames(_synthetic(gap_at_s=2.0), FrameConfig(max_gap_s=0.1))
    assert len(fr.spans) == 2
    assert any("tactile silent" in n for n in fr.notes)
    first_end, second_start = fr.spans[0].times_ns[-1], fr.spans[1].times_ns[0]
    assert second_start - first_end > 0.3e9
    # a threshold above the gap keeps one span; a short remainder is dropped and reported
    assert len(episode_frames(_synthetic(gap_at_s=2.0), FrameConfig(max_gap_s=0.5)).spans) == 1
    short = episode_frames(_synthetic(gap_at_s=0.3), FrameConfig(max_gap_s=0.1))
    assert len(short.spans) == 1 and any("shorter than one chunk" in n for n in short.notes)


def test_a_hole_in_the_online_joints_is_retargeted_from_the_encoders_as_online(
    human_dir: Path, tmp_path: Path
) -> None:
    from uvta.archive.topics import EXO
    from uvta.archive.writer import EpisodeWriter
    from uvta.capture.retarget import SHARPA_JOINTS

    src = open_episode(find_episodes(human_dir)[0])
    t0, _ = src.time_range()
    hole = (t0 + 2_000_000_000, t0 + 3_000_000_000)  # the online joints lost for 1 s
    holed = tmp_path / "holed.mcap"
    w = EpisodeWriter(holed)
    for name, data in src.metadata.items():
        w.add_metadata(name, data)
    online: dict[int, np.ndarray] = {}
    for m in src.messages():
        if m.topic == SHARPA_JOINTS:
            online[m.publish_time_ns] = np.asarray(m.message.positions)
            if hole[0] <= m.publish_time_ns < hole[1]:
                continue
        w.write(m.topic, m.message, m.log_time_ns, m.publish_time_ns)
    w.close()
    assert any(m.topic == EXO for m in src.messages([EXO]))

    s = read_streams(holed)
    assert any("retargeted" in n and EXO in n for n in s.notes), s.notes
    assert np.all(np.diff(s.joints.times_ns) >= 1e9 / 100 - 1)  # thinned to about 100 Hz
    # The fallback solves the encoders as the online worker did (poses, real dt): where both
    # solved the same sample, the postures agree to within what the warm start leaves.
    both = [k for k, t in enumerate(s.joints.times_ns) if int(t) in online]
    assert len(both) >= 10  # how many coincide depends on how busy the recorder was
    diff = np.abs(np.stack([s.joints.values[k] - online[int(s.joints.times_ns[k])] for k in both]))
    assert np.median(diff) < 0.01 and np.percentile(diff, 95) < 0.05, np.percentile(diff, 95)
