"""Processed episodes on disk: decode and resample each archive once, then memory-map it.

Decoding JPEG and resampling every epoch is what makes video datasets slow to train from, so
each episode is turned once into fixed-size arrays (frames as S x S uint8 RGB, touch, joints,
wrist pose, action chunks and masks) in `<cache>/<content hash>-<settings hash>/`. The key
is the archive's content hash (a changed archive is processed again) and a hash of
everything the processing depends on (frame settings, image size, VTPM layout, this
format's version). Hashing a large archive costs a full read, so each file's digest is
remembered with its size and modification time and recomputed only when those change.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import threading
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from uvta.archive.reader import ArchiveError
from uvta.training.frames import EpisodeFrames, FrameConfig, episode_frames
from uvta.training.streams import EpisodeRejected, EpisodeStreams, read_streams
from uvta.training.vtpm import DEFAULT_CONFIG, Vtpm, VtpmConfig

# 2: the measured wrist kept; 3: joint holes retargeted with poses and dt; 4: images decoded
# whole (not at a reduced DCT scale), as deployment decodes them; 5: a simulated episode's
# scene record kept in meta.json (the privileged state of uvta.training.privileged)
FORMAT_VERSION = 5
ARRAYS = ("images", "tactile", "joints", "action", "action_mask", "tactile_target",
          "tactile_mask", "image_offset_ns", "times_ns", "span", "wrist")  # fmt: skip
_HASH_INDEX = "digests.json"


def default_cache_dir() -> Path:
    """$UVTA_CACHE/frames, else ~/.cache/uvta/frames."""
    base = os.environ.get("UVTA_CACHE")
    return (Path(base) if base else Path.home() / ".cache" / "uvta") / "frames"


def file_digest(path: Path) -> str:
    """BLAKE2b of a file's bytes (hex)."""
    h = hashlib.blake2b(digest_size=20)
    with open(path, "rb") as f:
        while block := f.read(1 << 22):
            h.update(block)
    return h.hexdigest()


@dataclass
class CachedEpisode:
    """One processed episode: memory-mapped arrays plus what it came from."""

    directory: Path
    meta: dict[str, Any]
    arrays: dict[str, np.ndarray]
    archive: Path | None = None  # the file it was loaded for (meta["source"]: first seen)

    @property
    def embodiment(self) -> str:
        """ "human" or "robot"."""
        return str(self.meta["embodiment"])

    @property
    def frames(self) -> int:
        """Frames in the episode (all spans)."""
        return int(self.meta["frames"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]


def square_rgb(bgr: np.ndarray, size: int) -> np.ndarray:
    """A BGR camera image -> (3, size, size) uint8 RGB: its centre square, resized.

    The one image transform of training and deployment (uvta.training.policy uses it too)."""
    h, w = bgr.shape[:2]
    side = min(h, w)
    y0, x0 = (h - side) // 2, (w - side) // 2
    sq = cv2.resize(bgr[y0 : y0 + side, x0 : x0 + side], (size, size),
                    interpolation=cv2.INTER_AREA)  # fmt: skip
    return np.ascontiguousarray(sq[:, :, ::-1].transpose(2, 0, 1))  # BGR->RGB, HWC->CHW


def _image_array(jpegs: list[bytes], size: int) -> np.ndarray:
    """JPEGs -> (N, 3, size, size) uint8 RGB, decoded whole as the deployed robot decodes its
    camera (uvta.sim.mujoco_robot), then `square_rgb`: one image path, bit for bit."""
    out = np.empty((len(jpegs), 3, size, size), np.uint8)
    for i, data in enumerate(jpegs):
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"image {i} is not a decodable JPEG")
        out[i] = square_rgb(img, size)
    return out


def _concat(streams: EpisodeStreams, frames: EpisodeFrames, size: int) -> dict[str, np.ndarray]:
    spans = frames.spans
    used = np.unique(np.concatenate([s.image_index for s in spans]))
    images = _image_array([streams.images[i] for i in used], size)
    where = {int(k): j for j, k in enumerate(used)}
    out = {
        "images": np.concatenate([images[[where[int(k)] for k in s.image_index]] for s in spans]),
        "span": np.concatenate(
            [np.full(len(s.times_ns), i, np.int32) for i, s in enumerate(spans)]
        ),
    }
    for name in ARRAYS:
        if name not in out:
            out[name] = np.concatenate([getattr(s, name) for s in spans])
    return out


class EpisodeCache:
    """Processed episodes under one folder, for one set of processing settings."""

    def __init__(
        self,
        root: Path | str | None = None,
        frame_config: FrameConfig | None = None,
        image_size: int = 224,
        vtpm_config: Path | str = DEFAULT_CONFIG,
    ) -> None:
        self.root = Path(root) if root is not None else default_cache_dir()
        self.frame_config = frame_config or FrameConfig()
        self.image_size = image_size
        self.vtpm_config = Path(vtpm_config)
        self._vtpm: Vtpm | None = None
        settings = {
            "format": FORMAT_VERSION,
            "frames": asdict(self.frame_config),
            "image_size": image_size,
            "vtpm": hashlib.sha1(self.vtpm_config.read_bytes()).hexdigest(),
        }
        self.settings_hash = hashlib.sha1(json.dumps(settings, sort_keys=True).encode()).hexdigest()
        self._lock = threading.Lock()

    # -- keys ----------------------------------------------------------------------------------
    def digest(self, archive: Path) -> str:
        """Content hash of an archive, reusing the remembered one while size and mtime match."""
        archive = Path(archive).resolve()
        st = archive.stat()
        stamp = [st.st_size, st.st_mtime_ns]
        index_path = self.root / _HASH_INDEX
        with self._lock:
            index = _read_json(index_path)
            known = index.get(str(archive))
            if known and known["stamp"] == stamp:
                return str(known["digest"])
        digest = file_digest(archive)
        with self._lock:
            index = _read_json(index_path)
            index[str(archive)] = {"stamp": stamp, "digest": digest}
            _write_json(index_path, index)
        return digest

    def directory(self, archive: Path) -> Path:
        """Where the processed form of `archive` lives (whether or not it exists yet)."""
        return self.root / f"{self.digest(archive)}-{self.settings_hash[:12]}"

    # -- use -----------------------------------------------------------------------------------
    def cached(self, archive: Path) -> bool:
        """Whether `archive` was already processed (or rejected) with these settings."""
        d = self.directory(archive)
        return (d / "meta.json").is_file() or _rejected_marker(d).is_file()

    def load(self, archive: Path) -> CachedEpisode:
        """The processed episode, processing the archive first when needed.

        Raises uvta.archive.reader.ArchiveError (unreadable file) or EpisodeRejected (unusable);
        the verdict is remembered with the content hash, so a rejected archive is not read
        again until it changes."""
        archive = Path(archive)
        d = self.directory(archive)
        marker = _rejected_marker(d)
        if marker.is_file():
            kind, _, why = marker.read_text().partition("\n")
            why = why.replace(_THIS_FILE, str(archive))  # the path this caller gave
            raise (ArchiveError if kind == "archive" else EpisodeRejected)(f"{archive}: {why}")
        if not (d / "meta.json").is_file():
            try:
                self._process(archive, d)
            except (ArchiveError, EpisodeRejected) as e:
                why = str(e).removeprefix(f"{archive}: ")
                for name in {str(archive.resolve()), str(archive)}:  # a copy has another path
                    why = why.replace(name, _THIS_FILE)
                kind = "archive" if isinstance(e, ArchiveError) else "episode"
                self.root.mkdir(parents=True, exist_ok=True)
                tmp = marker.with_name(f".{marker.name}.{os.getpid()}")
                tmp.write_text(f"{kind}\n{why}")
                os.replace(tmp, marker)
                raise
        meta = json.loads((d / "meta.json").read_text())
        arrays = {n: np.load(d / f"{n}.npy", mmap_mode="r") for n in ARRAYS}
        return CachedEpisode(d, meta, arrays, archive)

    def _process(self, archive: Path, target: Path) -> None:
        if self._vtpm is None:
            self._vtpm = Vtpm(VtpmConfig.load(self.vtpm_config))
        streams = read_streams(archive, self._vtpm)
        frames = episode_frames(streams, self.frame_config)
        if not frames.spans:
            why = "; ".join(frames.notes) or "no frames"
            raise EpisodeRejected(f"{archive}: nothing usable ({why})")
        try:
            arrays = _concat(streams, frames, self.image_size)
        except ValueError as e:
            raise EpisodeRejected(f"{archive}: {e}") from None
        meta = {
            "source": str(archive.resolve()),
            "embodiment": streams.embodiment,
            "task": streams.task,
            "episode_id": streams.episode_id,
            "frames": frames.frames,
            "spans": [len(s.times_ns) for s in frames.spans],
            "baseline": frames.baseline.tolist(),
            "notes": streams.notes + frames.notes,
            "image_offset_ms_max": float(np.abs(arrays["image_offset_ns"]).max() / 1e6),
            "settings": self.settings_hash,
            "scene": streams.scene,
        }
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".processing-", dir=self.root))
        try:
            for name, a in arrays.items():
                np.save(tmp / f"{name}.npy", np.ascontiguousarray(a))
            (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
            try:
                os.replace(tmp, target)  # appears whole or not at all
            except OSError:
                if not (target / "meta.json").is_file():  # not another process's copy
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)


_THIS_FILE = "{archive}"  # stands for the file's path in a stored verdict


def _rejected_marker(directory: Path) -> Path:
    return directory.with_name(directory.name + ".rejected")


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _write_json(path: Path, data: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data))
    os.replace(tmp, path)


__all__ = [
    "ARRAYS",
    "CachedEpisode",
    "EpisodeCache",
    "default_cache_dir",
    "file_digest",
    "square_rgb",
]
