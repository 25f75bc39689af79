"""A LeRobot dataset (format v3.0) on disk: create one, or append episodes to one.

The layout is LeRobot's own: `meta/info.json` (features, fps, totals), `meta/stats.json`,
`meta/tasks.parquet` (task strings as the pandas index), `meta/episodes/chunk-C/file-F.parquet`
(one row per episode: where its rows and video frames are, its statistics), and
`data/chunk-C/file-F.parquet` (one row per frame, one row group per episode) and
`videos/<key>/chunk-C/file-F.mp4` (many episodes per file, frames back to back at the
dataset's fps, so an episode's frame j sits at `from_timestamp + j / fps`).

Written with pyarrow and PyAV only. A run never rewrites a data or video file: it adds new
ones after the last, staged in `.uvta-export-partial/` and moved in when the run finishes,
after which the metadata files are replaced; an interrupted run leaves the dataset as it was.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from uvta.training.lerobot_stats import Stats, aggregate, feature_stats, image_stats

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILE_MB, VIDEO_FILE_MB = 100, 200  # a new file once the current one is this large
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EXPORT_FILE = "meta/uvta_export.json"  # what wrote the dataset, and with which settings
STAGING = ".uvta-export-partial"
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
# LeRobot's encoder settings: a keyframe every 2 frames keeps random access cheap.
_CODEC_OPTIONS = {"libsvtav1": {"g": "2", "crf": "30", "preset": "12"},
                  "libx264": {"g": "2", "crf": "30"}}  # fmt: skip


class ExportError(Exception):
    """An output folder or dataset that cannot be written: one line, what to do."""


def pick_codec() -> str:
    """libsvtav1 (AV1, LeRobot's default) when PyAV has it, else libx264 (H.264)."""
    for codec in _CODEC_OPTIONS:
        if codec in av.codecs_available:
            return codec
    raise ExportError("PyAV has neither libsvtav1 nor libx264; install the PyPI `av` wheel")


@dataclass
class LeRobotEpisode:
    """One episode to add: per-frame values, video frames and episode metadata columns."""

    task: str
    values: dict[str, np.ndarray]  # numeric feature -> (T,) or (T, D)
    videos: dict[str, np.ndarray]  # video key -> (T, 3, H, W) uint8 RGB
    columns: dict[str, Any] = field(default_factory=dict)  # extra meta/episodes columns

    @property
    def length(self) -> int:
        """Frames in the episode."""
        return len(next(iter(self.values.values())))


def output_state(root: Path) -> str:
    """What is at `root`: new (absent or empty), ours (written by uvta-export), lerobot
    (another writer's dataset), file, or other (a folder that is not a dataset)."""
    if not root.exists():
        return "new"
    if not root.is_dir():
        return "file"
    if not any(p.name != STAGING for p in root.iterdir()):
        return "new"
    if (root / EXPORT_FILE).is_file() and (root / "meta" / "info.json").is_file():
        return "ours"
    return "lerobot" if (root / "meta" / "info.json").is_file() else "other"


def _next_slot(chunk: int, file: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)


def _read_episodes(root: Path) -> pa.Table | None:
    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    return pa.concat_tables([pq.read_table(f) for f in files]) if files else None


class _Video:
    """One mp4 being written: frames at 1/fps, PTS continuous across episodes."""

    def __init__(self, path: Path, fps: int, codec: str, height: int, width: int) -> None:
        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner unless told
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.fps, self.frames = path, fps, 0
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream(codec, rate=fps, options=_CODEC_OPTIONS[codec])
        self.stream.pix_fmt = "yuv420p"
        self.stream.width, self.stream.height = width, height

    def add(self, frames: np.ndarray) -> None:
        for chw in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(chw.transpose(1, 2, 0)),
                                               format="rgb24")  # fmt: skip
            frame.pts, frame.time_base = self.frames, Fraction(1, self.fps)
            self.container.mux(self.stream.encode(frame))
            self.frames += 1

    def close(self) -> None:
        self.container.mux(self.stream.encode())
        self.container.close()


def video_info(path: Path) -> dict[str, Any]:
    """The `info` block LeRobot keeps for a video feature, read from the file."""
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        return {"video.height": s.height, "video.width": s.width,
                "video.codec": s.codec_context.codec.canonical_name,
                "video.pix_fmt": s.codec_context.pix_fmt, "video.is_depth_map": False,
                "video.fps": int(s.base_rate), "video.channels": 3,
                "has_audio": False}  # fmt: skip


def _arrow_type(ft: dict) -> pa.DataType:
    scalar = pa.from_numpy_dtype(np.dtype(ft["dtype"]))
    return scalar if ft["shape"] == [1] else pa.list_(scalar, ft["shape"][0])


def _hf_type(ft: dict) -> dict:
    value = {"dtype": ft["dtype"], "_type": "Value"}
    return value if ft["shape"] == [1] else {"feature": value, "length": ft["shape"][0],
                                             "_type": "List"}  # fmt: skip


def _column(values: np.ndarray, ft: dict) -> pa.Array:
    arr = np.ascontiguousarray(values, np.dtype(ft["dtype"]))
    if ft["shape"] == [1]:
        return pa.array(arr.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)), ft["shape"][0])


def _tasks_table(tasks: list[str]) -> pa.Table:
    """tasks.parquet as pandas writes it: the task string is the index, then task_index."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                     "numpy_type": "object", "metadata": None}],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }  # fmt: skip
    t = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                  "__index_level_0__": pa.array(tasks, pa.string())})  # fmt: skip
    return t.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _stats_from_row(row: dict[str, Any]) -> dict[str, Stats]:
    out: dict[str, Stats] = {}
    for key, value in row.items():
        if key.startswith("stats/"):
            feature, _, stat = key[len("stats/") :].rpartition("/")
            out.setdefault(feature, {})[stat] = np.asarray(value)
    return out


def _write_json(path: Path, doc: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=4, ensure_ascii=False))


class DatasetWriter:
    """Adds episodes to a LeRobot dataset at `root`, new (or `replace`d) or existing.

    `features` are the numeric per-frame features (LeRobot feature dicts); `video_shapes`
    names the video features and their frame height and width."""

    def __init__(
        self,
        root: Path,
        fps: int,
        features: dict[str, dict],
        video_shapes: dict[str, tuple[int, int]],
        settings: dict[str, Any],
        robot_type: str,
        replace: bool = False,
    ) -> None:
        self.root, self.fps, self.robot_type = Path(root), fps, robot_type
        self.video_shapes, self.settings, self.replace = video_shapes, settings, replace
        self.codec = pick_codec()
        videos = {k: {"dtype": "video"} for k in video_shapes}  # filled in by _info
        self.features = {**features, **videos, **DEFAULT_FEATURES}
        self.numeric = [k for k, ft in self.features.items() if ft["dtype"] != "video"]
        self.schema = pa.schema(
            [(k, _arrow_type(self.features[k])) for k in self.numeric],
            metadata={b"huggingface": json.dumps({"info": {"features": {
                k: _hf_type(self.features[k]) for k in self.numeric}}}).encode()},
        )  # fmt: skip
        self.staging = self.root / STAGING
        self._old = None if replace else _read_episodes(self.root)
        self._check_existing()
        old_rows = self._old.to_pylist() if self._old is not None else []
        self.episode_stats = [_stats_from_row(r) for r in old_rows]
        self.episodes = len(old_rows)
        self.frames = int(old_rows[-1]["dataset_to_index"]) if old_rows else 0
        self.tasks = self._old_tasks() if old_rows else []
        last = old_rows[-1] if old_rows else {}

        def after(prefix: str) -> tuple[int, int]:
            if not last:
                return (0, 0)
            return _next_slot(int(last[f"{prefix}chunk_index"]), int(last[f"{prefix}file_index"]))

        self._data_slot = after("data/")
        self._video_slot = {k: after(f"videos/{k}/") for k in video_shapes}
        self._episodes_slot = after("meta/episodes/")
        self._rows: list[dict[str, Any]] = []
        self._data: pq.ParquetWriter | None = None
        self._videos: dict[str, _Video] = {}
        shutil.rmtree(self.staging, ignore_errors=True)  # what an interrupted run left

    # -- the dataset already there --------------------------------------------------------------
    def _check_existing(self) -> None:
        if self._old is None:
            return
        info_path = self.root / "meta" / "info.json"
        info = json.loads(info_path.read_text())
        n = self._old.num_rows
        ok = self._old["episode_index"].to_pylist() == list(range(n))
        if not ok or info.get("total_episodes") != n:
            raise ExportError(f"{self.root}: meta/info.json and meta/episodes disagree; "
                              "rebuild it with --force")  # fmt: skip
        if info.get("fps") != self.fps:
            fps = info.get("fps")
            raise ExportError(f"{self.root}: the dataset is at {fps} fps, not {self.fps}; "
                              f"pass --fps {fps}, or --force to rebuild")  # fmt: skip
        for key, (h, w) in self.video_shapes.items():
            shape = info.get("features", {}).get(key, {}).get("shape")
            if shape != [h, w, 3]:
                raise ExportError(f"{self.root}: {key} is {shape}, not [{h}, {w}, 3]; use "
                                  "the same --image-size, or --force to rebuild")  # fmt: skip

    def _old_tasks(self) -> list[str]:
        table = pq.read_table(self.root / "meta" / "tasks.parquet")
        order = np.argsort(table["task_index"].to_numpy())
        return [table["__index_level_0__"].to_pylist()[i] for i in order]

    def column(self, name: str) -> list[Any]:
        """An episode-metadata column of the episodes already in the dataset."""
        if self._old is None or name not in self._old.column_names:
            return []
        return self._old[name].to_pylist()

    # -- adding -------------------------------------------------------------------------------
    def _staged(self, relative: str) -> Path:
        p = self.staging / relative
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def _data_path(self) -> str:
        c, f = self._data_slot
        return DATA_PATH.format(chunk_index=c, file_index=f)

    def _video_path(self, key: str) -> str:
        c, f = self._video_slot[key]
        return VIDEO_PATH.format(video_key=key, chunk_index=c, file_index=f)

    def add(self, ep: LeRobotEpisode) -> None:
        """Append one episode (its rows, its video frames, its statistics)."""
        n, e = ep.length, self.episodes
        if ep.task not in self.tasks:
            self.tasks.append(ep.task)
        values = dict(ep.values)
        values |= {
            "timestamp": (np.arange(n) / self.fps).astype(np.float32),
            "frame_index": np.arange(n, dtype=np.int64),
            "episode_index": np.full(n, e, np.int64),
            "index": np.arange(self.frames, self.frames + n, dtype=np.int64),
            "task_index": np.full(n, self.tasks.index(ep.task), np.int64),
        }
        row: dict[str, Any] = {"episode_index": e, "tasks": [ep.task], "length": n}
        if self._data is None:
            self._data = pq.ParquetWriter(self._staged(self._data_path()), self.schema,
                                          compression="snappy")  # fmt: skip
        row["data/chunk_index"], row["data/file_index"] = self._data_slot
        table = pa.table([_column(values[k], self.features[k]) for k in self.numeric],
                         schema=self.schema)  # fmt: skip
        self._data.write_table(table)  # one row group per episode
        row["dataset_from_index"], row["dataset_to_index"] = self.frames, self.frames + n
        stats = {k: feature_stats(values[k]) for k in self.numeric}
        for key, frames in ep.videos.items():
            video = self._videos.get(key)
            if video is None:
                h, w = self.video_shapes[key]
                video = _Video(self._staged(self._video_path(key)), self.fps, self.codec, h, w)
                self._videos[key] = video
            c, f = self._video_slot[key]
            row |= {f"videos/{key}/chunk_index": c, f"videos/{key}/file_index": f,
                    f"videos/{key}/from_timestamp": video.frames / self.fps,
                    f"videos/{key}/to_timestamp": (video.frames + n) / self.fps}  # fmt: skip
            video.add(frames)
            stats[key] = image_stats(frames)
        row |= ep.columns
        for feature, st in stats.items():
            row |= {f"stats/{feature}/{k}": v.tolist() for k, v in st.items()}
        self._rows.append(row)
        self.episode_stats.append(stats)
        self.episodes += 1
        self.frames += n
        self._roll()

    def _roll(self) -> None:
        """Start new files once the current ones reach LeRobot's sizes."""
        if self._data is not None:
            path = self.staging / self._data_path()
            if path.stat().st_size >= DATA_FILE_MB * 1e6:
                self._data.close()
                self._data = None
                self._data_slot = _next_slot(*self._data_slot)
        for key, video in list(self._videos.items()):
            # the muxer creates the file with its first packet (the encoder looks ahead)
            if video.path.exists() and video.path.stat().st_size >= VIDEO_FILE_MB * 1e6:
                video.close()
                del self._videos[key]
                self._video_slot[key] = _next_slot(*self._video_slot[key])

    # -- finishing ----------------------------------------------------------------------------
    def _close_files(self) -> None:
        if self._data is not None:
            self._data.close()
            self._data = None
        for video in self._videos.values():
            video.close()
        self._videos = {}

    def abort(self) -> None:
        """Drop what this run staged; the dataset stays as it was."""
        try:
            self._close_files()
        finally:
            shutil.rmtree(self.staging, ignore_errors=True)

    def finish(self) -> None:
        """Move the new files in and rewrite the metadata (info.json last)."""
        self._close_files()
        if self._rows:
            c, f = self._episodes_slot
            for r in self._rows:
                r["meta/episodes/chunk_index"], r["meta/episodes/file_index"] = c, f
            path = self._staged(EPISODES_PATH.format(chunk_index=c, file_index=f))
            pq.write_table(pa.Table.from_pylist(self._rows), path, compression="snappy")
        meta = self.staging / "meta"
        pq.write_table(_tasks_table(self.tasks), self._staged("meta/tasks.parquet"))
        stats = {}
        for k in self.features if self.episode_stats else ():
            pooled = aggregate([e[k] for e in self.episode_stats])
            stats[k] = {s: v.tolist() for s, v in pooled.items()}
        _write_json(meta / "stats.json", stats)
        _write_json(meta / "uvta_export.json", self.settings)
        info = self._info()
        if self.replace:
            for name in ("meta", "data", "videos"):
                shutil.rmtree(self.root / name, ignore_errors=True)
        for part in ("data", "videos", "meta"):  # the metadata that points at files last
            for p in sorted((self.staging / part).rglob("*")):
                if p.is_file():
                    target = self.root / p.relative_to(self.staging)
                    target.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(p, target)
        _write_json(self.root / "meta" / "info.json.tmp", info)
        os.replace(self.root / "meta" / "info.json.tmp", self.root / "meta" / "info.json")
        shutil.rmtree(self.staging, ignore_errors=True)

    def _info(self) -> dict[str, Any]:
        features = json.loads(json.dumps(self.features))
        for key, (h, w) in self.video_shapes.items():
            features[key] = {"dtype": "video", "shape": [h, w, 3],
                             "names": ["height", "width", "channels"]}  # fmt: skip
            first = self.root / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
            staged = self.staging / first.relative_to(self.root)
            source = staged if staged.exists() else first
            if source.exists():
                features[key]["info"] = video_info(source)
        return {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": self.episodes,
            "total_frames": self.frames,
            "total_tasks": len(self.tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": VIDEO_FILE_MB,
            "fps": self.fps,
            "splits": {"train": f"0:{self.episodes}"} if self.episodes else {},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video_shapes else None,
            "features": features,
        }


__all__ = [
    "CODEBASE_VERSION",
    "EXPORT_FILE",
    "DatasetWriter",
    "ExportError",
    "LeRobotEpisode",
    "output_state",
    "pick_codec",
    "video_info",
]  # fmt: skip
