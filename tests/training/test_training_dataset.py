"""Processed-episode cache, rejected archives, statistics, sampler and the batch contract."""

from __future__ import annotations

import io
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from mcap.reader import make_reader
from mcap.writer import Writer

from uvta.training.cache import EpisodeCache
from uvta.training.cli import inspect, main
from uvta.training.dataset import DatasetError, UVTADataset, fit_normalizer, load_episodes
from uvta.training.sampler import BalancedSampler

# Recording the simulated human episode and training take minutes on a busy 2-core machine.
pytestmark = pytest.mark.timeout(900)

SMALL = 32  # image size for these tests


def _cache(tmp: Path) -> EpisodeCache:
    return EpisodeCache(tmp / "cache", image_size=SMALL)


def test_episodes_are_processed_once_and_again_when_the_archive_changes(
    robot_dir: Path, tmp_path: Path
) -> None:
    archive = tmp_path / "a" / "ep.mcap"
    archive.parent.mkdir()
    shutil.copy(robot_dir / "robot_0.mcap", archive)
    cache = _cache(tmp_path)
    first = cache.load(archive)
    stamp = (first.directory / "meta.json").stat().st_mtime_ns
    again = cache.load(archive)
    assert again.directory == first.directory
    assert (again.directory / "meta.json").stat().st_mtime_ns == stamp  # not processed again
    assert first["images"].shape[1:] == (3, SMALL, SMALL) and first["images"].dtype == np.uint8
    shutil.copy(robot_dir / "robot_1.mcap", archive)  # same path, other content
    changed = cache.load(archive)
    assert changed.directory != first.directory
    assert not np.array_equal(changed["action"], first["action"])


def _drop_topics(src: Path, dst: Path, prefix: str) -> None:
    """Copy an episode without the topics starting with `prefix` (a converter's mistake)."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader, w = make_reader(f), Writer(g)
        w.start()
        schemas, channels = {}, {}
        for schema, channel, msg in reader.iter_messages():
            if channel.topic.startswith(prefix):
                continue
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                )
            w.add_message(channels[channel.id], msg.log_time, msg.data, msg.publish_time)
        for m in make_reader(open(src, "rb")).iter_metadata():  # noqa: SIM115
            w.add_metadata(m.name, m.metadata)
        w.finish()


def test_unusable_archives_are_skipped_with_the_file_and_reason(
    robot_dir: Path, tmp_path: Path, make_robot_episode: Callable[..., Path]
) -> None:
    bad = tmp_path / "bad"
    bad.mkdir()
    good = bad / "good.mcap"
    shutil.copy(robot_dir / "robot_0.mcap", good)
    data = (robot_dir / "robot_1.mcap").read_bytes()
    (bad / "truncated.mcap").write_bytes(data[: len(data) // 2])
    (bad / "noise.mcap").write_bytes(b"not an episode at all")
    _drop_topics(robot_dir / "robot_2.mcap", bad / "no_touch.mcap", "/robot/tactile/")
    make_robot_episode(bad / "short.mcap", seed=5, duration_s=0.4)  # 12 frames: under one chunk
    lines: list[str] = []
    found = load_episodes([bad], _cache(tmp_path), progress=lines.append)
    assert [e.meta["source"] for e in found.episodes] == [str(good.resolve())]
    why = {r.path.name: r.reason for r in found.rejected}
    assert set(why) == {"truncated.mcap", "noise.mcap", "no_touch.mcap", "short.mcap"}
    assert "unfinished" in why["truncated.mcap"] and "uvta-repair" in why["truncated.mcap"]
    assert "not an MCAP file" in why["noise.mcap"]
    assert "/robot/tactile/thumb/deformation" in why["no_touch.mcap"]
    assert "shorter than one chunk" in why["short.mcap"]
    assert all(str(bad) in r for r in why.values())
    assert sum("warning: skipping" in line for line in lines) == 4
    # the verdicts are remembered with the content hash: not read again, still reported
    again: list[str] = []
    second = load_episodes([bad], _cache(tmp_path), progress=again.append)
    assert not any("processing" in line for line in again)
    assert {r.path.name: r.reason for r in second.rejected} == why
    with pytest.raises(DatasetError, match="--strict"):
        load_episodes([bad], _cache(tmp_path), strict=True, progress=lines.append)


def test_statistics_are_per_embodiment_and_normalise_into_range(
    robot_dir: Path, human_dir: Path, tmp_path: Path
) -> None:
    found = load_episodes([robot_dir, human_dir], _cache(tmp_path), progress=lambda _m: None)
    assert {e.embodiment for e in found.episodes} == {"human", "robot"}
    norm = fit_normalizer(found.episodes)
    h, r = norm.stats["human"]["tactile"], norm.stats["robot"]["tactile"]
    assert h.high.max() > 500 and r.high.max() < 255  # FSR counts vs VTPM deformation
    for emb in ("human", "robot"):
        a = norm.stats[emb]["action"]
        assert np.array_equal(a.low[3:9], -np.ones(6)) and np.array_equal(a.high[3:9], np.ones(6))
    ds = UVTADataset(found.episodes, norm)
    batch = ds.__getitems__(list(range(0, len(ds), 7)))
    m = batch["action_mask"]
    assert batch["action"][m].min() >= -1.0 - 1e-5 and batch["action"][m].max() <= 1.0 + 1e-5
    assert batch["tactile"].abs().max() <= 1.0 + 1e-5
    # the round trip through the robot statistics
    robot = batch["embodiment"] == 1
    raw = norm.unnormalize("robot", "action", batch["action"][robot])
    back = norm.normalize("robot", "action", raw.numpy())
    assert np.allclose(back, batch["action"][robot].numpy(), atol=1e-5)


def test_batches_follow_the_model_contract(robot_dir: Path, tmp_path: Path) -> None:
    found = load_episodes([robot_dir], _cache(tmp_path), progress=lambda _m: None)
    ds = UVTADataset(found.episodes, fit_normalizer(found.episodes))
    b = ds.__getitems__([5, 0, len(ds) - 1, 3])
    shapes = {k: (tuple(v.shape), v.dtype) for k, v in b.items()}
    assert shapes == {
        "image": ((4, 3, SMALL, SMALL), torch.uint8),
        "tactile": ((4, 20), torch.float32),
        "proprio": ((4, 22), torch.float32),
        "action": ((4, 16, 31), torch.float32),
        "action_mask": ((4, 16), torch.bool),
        "tactile_target": ((4, 16, 20), torch.float32),
        "tactile_mask": ((4, 16), torch.bool),
        "embodiment": ((4,), torch.int64),
    }
    one = ds[3]
    assert torch.equal(one["action"], b["action"][3])  # batches keep the asked order
    assert b["action_mask"][2].sum() == 1  # the last frame: one real step, then padding


def test_the_sampler_gives_each_embodiment_equal_mass() -> None:
    emb = np.r_[np.zeros(900, np.int64), np.ones(100, np.int64)]
    s = BalancedSampler(emb, num_samples=20_000, seed=1)
    draws = np.array(list(s))
    assert abs((emb[draws] == 1).mean() - 0.5) < 0.02
    s.set_epoch(1)
    assert not np.array_equal(draws, np.array(list(s)))  # a new stream per epoch
    ranks = [set(BalancedSampler(emb, 1000, seed=1, rank=r, world_size=2)) for r in (0, 1)]
    assert len(list(BalancedSampler(emb, 1000, seed=1, rank=0, world_size=2))) == 500
    assert ranks[0] != ranks[1]


def test_inspect_prints_embodiments_ranges_and_rejects(
    robot_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    extra = tmp_path / "more"
    extra.mkdir()
    (extra / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)
    code = main(["--archives", str(robot_dir), str(extra), "--inspect", "--config", "tiny",
                 "--cache", str(tmp_path / "c")])  # fmt: skip
    assert code == 0
    out = capsys.readouterr().out
    # three 4 s episodes of 121 frames each: the starting state and 120 control periods
    assert out.splitlines()[2].split() == ["robot", "3", "363", "12.1"]
    assert "normalisation ranges" in out and "VTPM deformation" in out
    assert "rejected: 1" in out and "broken.mcap" in out
    buf = io.StringIO()
    inspect(load_episodes([robot_dir], _cache(tmp_path), progress=lambda _m: None), buf)
    rows = {line.split()[0]: line.split()[1:] for line in buf.getvalue().splitlines()[1:3]}
    assert rows["robot"][0] == "3" and rows["human"][0] == "0"
    assert main(["--archives", str(robot_dir), "--inspect", "--strict", "--config", "tiny",
                 "--cache", str(tmp_path / "c")]) == 0  # fmt: skip
    assert main(["--archives", str(extra), "--inspect", "--strict", "--config", "tiny",
                 "--cache", str(tmp_path / "c")]) == 2  # fmt: skip
