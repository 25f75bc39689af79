"""`uvta-export lerobot`, read back without LeRobot: pyarrow for the parquet files, PyAV for
the videos, the trainer's own cache and the archives for what the frames must be."""

from __future__ import annotations

import contextlib
import hashlib
import io
import itertools
import json
import shutil
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from uvta.archive.layout import find_episodes
from uvta.archive.reader import ArchiveError, open_episode
from uvta.archive.topics import ROBOT_EE_POSE
from uvta.hand import JOINT_NAMES
from uvta.training.cache import EpisodeCache
from uvta.training.export_cli import main
from uvta.training.frames import FrameConfig
from uvta.training.lerobot_export import STAGING, DatasetWriter, LeRobotEpisode
from uvta.training.lerobot_stats import image_stats
from uvta.training.streams import EpisodeRejected

# Recording the simulated human episode takes a while on a busy 2-core machine.
pytestmark = pytest.mark.timeout(900)

SMALL = 32  # image size for these tests
TASK = "liquid_transfer"
VIDEO = "observation.images.wrist"


def _run(*argv: str | Path) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["lerobot", *map(str, argv)])
    return rc, out.getvalue(), err.getvalue()


def _export(cache: Path, out: Path, *archives: Path, extra: tuple = ()) -> tuple[int, str, str]:
    return _run("--archives", *archives, "--task", TASK, "--out", out, "--cache", cache,
                "--image-size", SMALL, "--workers", 1, *extra)  # fmt: skip


def _table(root: Path, pattern: str) -> pa.Table:
    return pa.concat_tables([pq.read_table(f) for f in sorted(root.glob(pattern))])


def _info(root: Path) -> dict:
    return json.loads((root / "meta" / "info.json").read_text())


def _blake(path: Path) -> str:
    return hashlib.blake2b(path.read_bytes(), digest_size=20).hexdigest()


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}  # fmt: skip


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def exported(
    robot_dir: Path, human_dir: Path, cache_dir: Path, tmp_path_factory: pytest.TempPathFactory
) -> tuple[Path, str, str]:
    """Three robot episodes and one human episode, exported once."""
    out = tmp_path_factory.mktemp("lerobot") / "ds"
    rc, stdout, stderr = _export(cache_dir, out, robot_dir, human_dir)
    assert rc == 0, stderr
    return out, stdout, stderr


def _cached(cache_dir: Path, archive: Path):  # the trainer's frames of one archive
    return EpisodeCache(cache_dir, FrameConfig(rate_hz=30.0), SMALL).load(archive)


def _human(human_dir: Path, cache_dir: Path) -> Path:
    """The simulated human capture, or a skip when the trainer itself rejects it (a capture
    recorded on a machine too busy to keep the camera and trackers running)."""
    path = find_episodes(human_dir)[0]
    try:
        _cached(cache_dir, path)
    except (ArchiveError, EpisodeRejected) as e:
        pytest.skip(f"the trainer rejects the simulated human capture: {e}")
    return path


def _archives(robot_dir: Path, human_dir: Path) -> dict[str, Path]:
    return {_blake(p): p for d in (robot_dir, human_dir) for p in d.rglob("*.mcap")}


def _accepted(robot_dir: Path, human_dir: Path, cache_dir: Path) -> set[Path]:
    """The archives the trainer takes frames from."""
    out = set()
    for p in _archives(robot_dir, human_dir).values():
        with contextlib.suppress(ArchiveError, EpisodeRejected):
            _cached(cache_dir, p)
            out.add(p)
    return out


def test_layout_and_features_follow_lerobot_v3(exported: tuple[Path, str, str]) -> None:
    out, stdout, stderr = exported
    info = _info(out)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30
    f = info["features"]
    assert list(f)[-5:] == ["timestamp", "frame_index", "episode_index", "index", "task_index"]
    assert f["observation.state"]["shape"] == [31]
    assert f["observation.state"]["names"][:22] == list(JOINT_NAMES)
    assert f["observation.state"]["names"][22:25] == ["wrist.x", "wrist.y", "wrist.z"]
    assert f["observation.tactile"]["shape"] == [20]
    assert f["observation.tactile"]["names"][0] == "thumb.distal_radial"
    assert f["observation.tactile"]["names"][-1] == "little.proximal_ulnar"
    assert f["action"]["shape"] == [31] and f["action"]["names"][9:] == list(JOINT_NAMES)
    assert f[VIDEO]["shape"] == [SMALL, SMALL, 3]
    assert f[VIDEO]["names"] == ["height", "width", "channels"]
    vinfo = f[VIDEO]["info"]
    assert vinfo["video.codec"] in ("av1", "h264") and vinfo["video.pix_fmt"] == "yuv420p"
    assert vinfo["video.fps"] == 30 and vinfo["video.is_depth_map"] is False
    data = _table(out, "data/*/*.parquet")
    assert VIDEO not in data.column_names
    assert data.schema.field("observation.state").type == pa.list_(pa.float32(), 31)
    assert data.schema.field("timestamp").type == pa.float32()
    assert data.schema.field("index").type == pa.int64()
    episodes = _table(out, "meta/episodes/*/*.parquet")
    assert info["total_frames"] == data.num_rows == sum(episodes["length"].to_pylist())
    assert info["total_episodes"] == episodes.num_rows >= 3
    assert info["splits"] == {"train": f"0:{episodes.num_rows}"}
    tasks = pq.read_table(out / "meta" / "tasks.parquet")
    assert tasks["__index_level_0__"].to_pylist() == [TASK]
    assert tasks["task_index"].to_pylist() == [0]
    pandas_meta = json.loads(tasks.schema.metadata[b"pandas"])
    assert pandas_meta["index_columns"] == ["__index_level_0__"]
    assert "exported" in stdout and "video lib" in stdout
    assert "exported 1/" in stderr and "ETA" in stderr  # the progress lines


def test_rows_are_the_trainers_frames_and_trace_to_their_archive(
    exported: tuple[Path, str, str], robot_dir: Path, human_dir: Path, cache_dir: Path
) -> None:
    out = exported[0]
    data = _table(out, "data/*/*.parquet")
    episodes = _table(out, "meta/episodes/*/*.parquet").to_pylist()
    assert data["index"].to_pylist() == list(range(data.num_rows))
    archives = _archives(robot_dir, human_dir)
    seen = set()
    for ep in episodes:
        rows = data.slice(ep["dataset_from_index"], ep["length"])
        assert set(rows["episode_index"].to_pylist()) == {ep["episode_index"]}
        n = ep["length"]
        assert rows["frame_index"].to_pylist() == list(range(n))
        assert np.array_equal(rows["timestamp"].to_numpy(), (np.arange(n) / 30).astype(np.float32))
        archive = archives[ep["uvta/archive_hash"]]  # the content hash names the file
        root = robot_dir if robot_dir in archive.parents else human_dir
        assert ep["uvta/archive"] == archive.relative_to(root).as_posix()
        seen.add(archive)
        cached = _cached(cache_dir, archive)
        sel = (np.asarray(cached["span"]) == ep["uvta/span"]) & np.asarray(cached["action_mask"])[
            :, 0
        ]
        state = np.stack(rows["observation.state"].to_numpy(zero_copy_only=False))
        assert np.array_equal(state[:, :22], np.asarray(cached["joints"])[sel])
        tactile = np.stack(rows["observation.tactile"].to_numpy(zero_copy_only=False))
        assert np.array_equal(tactile, np.asarray(cached["tactile"])[sel])
        action = np.stack(rows["action"].to_numpy(zero_copy_only=False))
        assert np.array_equal(action, np.asarray(cached["action"])[sel, 0])
        times = rows["capture_time_ns"].to_numpy()
        assert np.array_equal(times, np.asarray(cached["times_ns"])[sel])
        assert np.all(np.abs(np.diff(times) - 1e9 / 30) <= 1)  # one 30 Hz grid, no gap
        embodiment = ep["uvta/embodiment"]
        assert set(rows["embodiment"].to_pylist()) == {0 if embodiment == "human" else 1}
        assert ep["uvta/operator"] == open_episode(archive).session["operator"]
        if embodiment == "robot":
            assert ep["uvta/calibration_id"] == "robot-sim" and ep["uvta/degraded"] is False
            _wrist_matches_the_archive(archive, times, state[:, 22:])
    assert seen == _accepted(robot_dir, human_dir, cache_dir) >= set(robot_dir.glob("*.mcap"))


def _wrist_matches_the_archive(archive: Path, times: np.ndarray, pose: np.ndarray) -> None:
    """The state's wrist is the measured end-effector pose at the frame's capture time."""
    t, xyz = [], []
    for m in open_episode(archive).messages([ROBOT_EE_POSE]):
        p = m.message.pose.position
        t.append(m.publish_time_ns)
        xyz.append((p.x, p.y, p.z))
    order = np.argsort(t)
    t, xyz = np.asarray(t)[order], np.asarray(xyz)[order]
    expected = np.stack([np.interp(times, t, xyz[:, i]) for i in range(3)], 1)
    assert np.abs(pose[:, :3] - expected).max() < 1e-5  # m; float32
    c0, c1 = pose[:, 3:6], pose[:, 6:9]
    assert np.allclose(np.linalg.norm(c0, axis=1), 1, atol=1e-5)
    assert np.allclose((c0 * c1).sum(1), 0, atol=1e-5)


def test_video_frames_are_the_cached_images_at_their_timestamps(
    exported: tuple[Path, str, str], robot_dir: Path, human_dir: Path, cache_dir: Path
) -> None:
    out = exported[0]
    episodes = _table(out, "meta/episodes/*/*.parquet").to_pylist()
    archives = _archives(robot_dir, human_dir)
    errors = []
    for path in sorted((out / "videos" / VIDEO).glob("*/*.mp4")):
        chunk, file = int(path.parent.name[-3:]), int(path.stem[-3:])
        with av.open(str(path)) as c:
            stream = c.streams.video[0]
            assert stream.codec_context.pix_fmt == "yuv420p" and int(stream.base_rate) == 30
            decoded = [(float(fr.time), fr.key_frame, fr.to_ndarray(format="rgb24"))
                       for fr in c.decode(stream)]  # fmt: skip
        times = np.array([d[0] for d in decoded])
        key = [d[1] for d in decoded]
        assert key[0] and all(a or b for a, b in itertools.pairwise(key))  # g=2
        where = [(e[f"videos/{VIDEO}/chunk_index"], e[f"videos/{VIDEO}/file_index"])
                 for e in episodes]  # fmt: skip
        mine = [e for e, w in zip(episodes, where, strict=True) if w == (chunk, file)]
        assert len(decoded) == sum(e["length"] for e in mine)
        for ep in mine:
            start = ep[f"videos/{VIDEO}/from_timestamp"]
            assert ep[f"videos/{VIDEO}/to_timestamp"] == pytest.approx(start + ep["length"] / 30)
            j = np.arange(ep["length"])
            # LeRobot looks a frame up at from_timestamp + timestamp, within 1e-4 s
            k = np.array([np.abs(times - (start + t)).argmin() for t in j / 30])
            assert np.abs(times[k] - (start + j / 30)).max() < 1e-4
            cached = _cached(cache_dir, archives[ep["uvta/archive_hash"]])
            sel = (np.asarray(cached["span"]) == ep["uvta/span"]) & np.asarray(
                cached["action_mask"]
            )[:, 0]
            want = np.asarray(cached["images"])[sel].transpose(0, 2, 3, 1).astype(np.float32)
            got = np.stack([decoded[i][2] for i in k]).astype(np.float32)
            err = np.abs(got - want).mean(axis=(1, 2, 3))
            errors.append(err)
            if ep["length"] > 30:  # each frame is closer to its image than to one 1 s away
                far = np.abs(got[30:] - want[:-30]).mean(axis=(1, 2, 3))
                assert np.mean(err[30:] < far) > 0.9
    err = np.concatenate(errors)
    print(f"video vs cached image: mean abs error {err.mean():.2f}, worst frame {err.max():.2f}")
    assert err.mean() < 6.0 and err.max() < 12.0  # of 255, 32 px AV1/H.264 at crf 30


def test_statistics_agree_with_the_exported_data(exported: tuple[Path, str, str]) -> None:
    out = exported[0]
    stats = json.loads((out / "meta" / "stats.json").read_text())
    data = _table(out, "data/*/*.parquet")
    for key in ("observation.state", "observation.tactile", "action", "index", "timestamp"):
        col = data[key]
        x = (
            np.stack(col.to_numpy(zero_copy_only=False))
            if pa.types.is_fixed_size_list(col.type)
            else col.to_numpy().reshape(-1, 1)
        )
        s = {k: np.asarray(v) for k, v in stats[key].items()}
        assert np.array_equal(s["min"], x.min(0)) and np.array_equal(s["max"], x.max(0))
        assert np.allclose(s["mean"], x.astype(np.float64).mean(0), rtol=1e-6, atol=1e-7)
        assert np.allclose(s["std"], x.astype(np.float64).std(0), rtol=1e-5, atol=1e-6)
        assert s["count"].tolist() == [data.num_rows]
        qs = np.stack([s[q] for q in ("min", "q01", "q10", "q50", "q90", "q99", "max")])
        assert np.all(np.diff(qs, axis=0) >= -1e-6)  # ordered, inside [min, max]
    image = {k: np.asarray(v) for k, v in stats[VIDEO].items()}
    assert image["mean"].shape == (3, 1, 1) and image["std"].shape == (3, 1, 1)
    assert image["min"].min() >= 0 and image["max"].max() <= 1
    episodes = _table(out, "meta/episodes/*/*.parquet").to_pylist()
    first = data.slice(0, episodes[0]["length"])
    per_episode = np.stack(first["observation.state"].to_numpy(zero_copy_only=False))
    assert np.array_equal(episodes[0]["stats/observation.state/min"], per_episode.min(0))


def test_exporting_again_appends_only_new_archives(
    robot_dir: Path, cache_dir: Path, tmp_path: Path
) -> None:
    archives, out = tmp_path / "archives", tmp_path / "ds"
    archives.mkdir()
    for name in ("robot_0.mcap", "robot_1.mcap"):
        shutil.copy(robot_dir / name, archives / name)
    assert _export(cache_dir, out, archives)[0] == 0
    before = _files(out)
    shutil.copy(robot_dir / "robot_2.mcap", archives / "robot_2.mcap")
    rc, stdout, stderr = _export(cache_dir, out, archives)
    assert rc == 0 and "2 archive(s) already in" in stderr
    after = _files(out)
    for name, content in before.items():  # data, videos and episode files are never rewritten
        if name.startswith(("data/", "videos/", "meta/episodes/")):
            assert after[name] == content, name
    assert "data/chunk-000/file-001.parquet" in after
    assert f"videos/{VIDEO}/chunk-000/file-001.mp4" in after
    episodes = _table(out, "meta/episodes/*/*.parquet").to_pylist()
    assert [e["uvta/archive"] for e in episodes] == ["robot_0.mcap", "robot_1.mcap",
                                                     "robot_2.mcap"]  # fmt: skip
    assert [e["episode_index"] for e in episodes] == [0, 1, 2]
    assert episodes[2]["dataset_from_index"] == episodes[1]["dataset_to_index"]
    assert episodes[2][f"videos/{VIDEO}/from_timestamp"] == 0.0  # a new video file
    data = _table(out, "data/*/*.parquet")
    assert data["index"].to_pylist() == list(range(data.num_rows))
    assert _info(out)["total_frames"] == data.num_rows
    assert json.loads((out / "meta" / "stats.json").read_text())["index"]["count"] == [
        data.num_rows
    ]
    rc, stdout, _ = _export(cache_dir, out, archives)
    assert rc == 0 and stdout.startswith("nothing new") and _files(out) == after


def test_existing_output_is_never_replaced_without_force(
    robot_dir: Path, cache_dir: Path, tmp_path: Path
) -> None:
    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "todo.txt").write_text("mine")
    for extra in ((), ("--force",)):
        rc, _, stderr = _export(cache_dir, mine, robot_dir / "robot_0.mcap", extra=extra)
        assert rc == 2 and stderr.count("\n") == 1 and "holds no LeRobot dataset" in stderr
    assert _files(mine) == {"todo.txt": b"mine"}
    out = tmp_path / "ds"
    assert _export(cache_dir, out, robot_dir)[0] == 0
    before = _files(out)
    rc, _, stderr = _run("--archives", robot_dir, "--task", TASK, "--out", out, "--cache",
                         cache_dir, "--image-size", SMALL, "--fps", 15)  # fmt: skip
    assert rc == 2 and stderr.count("\n") == 1 and "--fps 30" in stderr
    assert _files(out) == before
    rc, _, _ = _export(cache_dir, out, robot_dir / "robot_1.mcap", extra=("--force",))
    assert rc == 0
    episodes = _table(out, "meta/episodes/*/*.parquet").to_pylist()
    assert [e["uvta/archive"] for e in episodes] == ["robot_1.mcap"]  # rebuilt, not appended
    assert len(list(out.glob("data/*/*.parquet"))) == 1
    rc, _, stderr = _export(cache_dir, robot_dir, robot_dir)
    assert rc == 2 and "holds no LeRobot dataset" in stderr  # never into the archives
    rc, _, stderr = _export(cache_dir, tmp_path / "x", tmp_path / "missing")
    assert rc == 2 and stderr.count("\n") == 1 and "missing" in stderr


def _with_summary(src: Path, dst: Path, summary: dict[str, str]) -> None:
    """Copy an episode, replacing its `uvta.summary` record (a recorder that saw faults)."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader, w = make_reader(f), Writer(g)
        w.start()
        schemas, channels = {}, {}
        for schema, channel, msg in reader.iter_messages():
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                )
            w.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time)
        f.seek(0)
        for m in make_reader(f).iter_metadata():
            w.add_metadata(m.name, summary if m.name == "uvta.summary" else m.metadata)
        w.finish()


def test_rejected_and_degraded_archives_are_listed_and_strict_fails(
    robot_dir: Path, cache_dir: Path, tmp_path: Path
) -> None:
    archives = tmp_path / "archives"
    archives.mkdir()
    shutil.copy(robot_dir / "robot_0.mcap", archives / "good.mcap")
    data = (robot_dir / "robot_1.mcap").read_bytes()
    (archives / "truncated.mcap").write_bytes(data[: len(data) // 2])
    problems = "camera: 12 frames dropped"
    _with_summary(robot_dir / "robot_2.mcap", archives / "faulty.mcap",
                  {"degraded": "true", "problems": problems})  # fmt: skip
    strict = tmp_path / "strict"
    rc, _, stderr = _export(cache_dir, strict, archives, extra=("--strict",))
    assert rc == 2 and stderr.strip().splitlines()[-1].startswith("uvta-export: ")
    assert "truncated.mcap" in stderr.splitlines()[-1] and not strict.exists()
    out = tmp_path / "ds"
    rc, stdout, stderr = _export(cache_dir, out, archives)
    assert rc == 0
    assert "skipping" in stderr and "truncated.mcap" in stderr and "unfinished" in stderr
    assert f"faulty.mcap is degraded ({problems})" in stderr
    assert "rejected 1, degraded 1" in stdout
    episodes = _table(out, "meta/episodes/*/*.parquet").to_pylist()
    flags = {e["uvta/archive"]: (e["uvta/degraded"], e["uvta/problems"]) for e in episodes}
    assert flags == {"good.mcap": (False, ""), "faulty.mcap": (True, problems)}
    (archives / "truncated.mcap").unlink()
    rc, _, stderr = _export(cache_dir, tmp_path / "strict2", archives, extra=("--strict",))
    assert rc == 2 and "faulty.mcap is degraded" in stderr and "--strict" in stderr


def test_embodiment_selects_the_episodes(
    robot_dir: Path, human_dir: Path, cache_dir: Path, tmp_path: Path
) -> None:
    human = _human(human_dir, cache_dir)
    out = tmp_path / "human"
    rc, _, _ = _export(cache_dir, out, robot_dir, human_dir, extra=("--embodiment", "human"))
    assert rc == 0
    assert set(_table(out, "data/*/*.parquet")["embodiment"].to_pylist()) == {0}
    episodes = _table(out, "meta/episodes/*/*.parquet").to_pylist()
    assert {e["uvta/embodiment"] for e in episodes} == {"human"}
    assert {e["uvta/archive"] for e in episodes} == {human.relative_to(human_dir).as_posix()}
    assert {e["uvta/operator"] for e in episodes} == {open_episode(human).session["operator"]}
    robot = tmp_path / "robot"
    rc, _, _ = _export(cache_dir, robot, robot_dir, human_dir, extra=("--embodiment", "robot"))
    assert rc == 0
    assert set(_table(robot, "data/*/*.parquet")["embodiment"].to_pylist()) == {1}


def _writer(root: Path) -> DatasetWriter:
    features = {"observation.state": {"dtype": "float32", "shape": [2], "names": ["a", "b"]}}
    return DatasetWriter(root, 30, features, {VIDEO: (16, 16)}, {"writer": "test"}, "test")


def _episode(n: int, level: int) -> LeRobotEpisode:
    state = np.stack([np.arange(n), np.full(n, level)], 1).astype(np.float32)
    images = np.full((n, 3, 16, 16), level, np.uint8)
    return LeRobotEpisode("t", {"observation.state": state}, {VIDEO: images})


def test_an_unfinished_run_leaves_the_dataset_as_it_was(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    first = _writer(out)
    first.add(_episode(20, 50))
    first.finish()
    before = _files(out)
    killed = _writer(out)  # a run that dies after writing part of an episode's files
    killed.add(_episode(20, 100))
    killed._close_files()
    assert {k: v for k, v in _files(out).items() if not k.startswith(STAGING)} == before
    aborted = _writer(out)  # the next run clears what the dead one staged
    assert not (out / STAGING).exists()
    aborted.add(_episode(10, 150))
    aborted.abort()  # Ctrl-C: nothing of this run remains
    assert _files(out) == before
    last = _writer(out)
    last.add(_episode(10, 200))
    last.finish()
    episodes = _table(out, "meta/episodes/*/*.parquet").to_pylist()
    assert [e["length"] for e in episodes] == [20, 10] and _info(out)["total_frames"] == 30
    assert list(_info(out)["features"]) == ["observation.state", VIDEO, "timestamp",
                                            "frame_index", "episode_index", "index",
                                            "task_index"]  # fmt: skip
    mean = json.loads((out / "meta" / "stats.json").read_text())[VIDEO]["mean"]
    assert np.allclose(np.asarray(mean).reshape(3), (20 * 50 + 10 * 200) / 30 / 255)
    data = _table(out, "data/*/*.parquet")
    assert data["index"].to_pylist() == list(range(30))
    assert (
        np.stack(data["observation.state"].to_numpy(zero_copy_only=False))[20:, 1].tolist()
        == [200] * 10
    )


def test_image_statistics_are_numpys_over_lerobots_sample() -> None:
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (150, 3, 8, 10), dtype=np.uint8)
    frames[:, 2] //= 4  # channels differ
    stats = image_stats(frames, batch=7)
    # LeRobot samples 100 evenly spaced frames of a 150-frame episode
    pick = np.round(np.linspace(0, 149, 100)).astype(int)
    pixels = frames[pick].transpose(1, 0, 2, 3).reshape(3, -1) / 255.0
    assert stats["count"].tolist() == [100]
    for key, want in (("min", pixels.min(1)), ("max", pixels.max(1)), ("mean", pixels.mean(1)),
                      ("std", pixels.std(1)), ("q01", np.quantile(pixels, 0.01, axis=1)),
                      ("q50", np.quantile(pixels, 0.5, axis=1)),
                      ("q99", np.quantile(pixels, 0.99, axis=1))):  # fmt: skip
        assert stats[key].shape == (3, 1, 1)
        assert np.allclose(stats[key].reshape(3), want, atol=1e-12), key
