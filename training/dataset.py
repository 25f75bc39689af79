"""Training samples from processed episodes: the batch the model trains on.

`load_episodes` turns archive folders into processed, memory-mapped episodes (in parallel,
with progress) and says which archives were rejected and why; `UVTADataset` serves
normalised samples from them. A sample is one frame: its image, tactile token and joint
state, the 16-step action chunk and the next 16 tactile tokens, with masks for steps past
the end. Batches are gathered a whole batch at a time (`__getitems__`), one fancy index per
episode, which is what makes the cache fast to read.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from uvta.archive.layout import find_episodes
from uvta.archive.reader import ArchiveError
from uvta.training.cache import CachedEpisode, EpisodeCache
from uvta.training.config import ModelConfig
from uvta.training.normalizer import Normalizer
from uvta.training.privileged import privileged_state, scene_points
from uvta.training.streams import HUMAN, ROBOT, EpisodeRejected
from uvta.workers import child_of_parent, pool_size

EMBODIMENT_ID = {HUMAN: 0, ROBOT: 1}


class DatasetError(Exception):
    """No usable training data, or a rejected archive under --strict; one line."""


@dataclass
class Rejected:
    """An archive that gave no training data, and why."""

    path: Path
    reason: str


@dataclass
class EpisodeSet:
    """Processed episodes found under the archive folders, and what was left out."""

    episodes: list[CachedEpisode]
    rejected: list[Rejected] = field(default_factory=list)
    other_task: int = 0  # episodes of other tasks, not used

    def by_embodiment(self, embodiment: str) -> list[CachedEpisode]:
        """The episodes of one embodiment."""
        return [e for e in self.episodes if e.embodiment == embodiment]


def _process_one(cache_args: tuple, path: str) -> str:
    """Worker: process one archive into the cache; returns its cache directory."""
    cache = EpisodeCache(*cache_args)
    return str(cache.load(Path(path)).directory)


def load_episodes(
    archives: Iterable[Path | str],
    cache: EpisodeCache,
    task: str | None = None,
    strict: bool = False,
    workers: int = 0,
    progress: Callable[[str], None] | None = None,
) -> EpisodeSet:
    """Find, process (once) and open every episode under `archives`.

    A corrupt or unusable archive is skipped and listed in `rejected` (with `strict`, raises
    DatasetError instead). `workers` > 1 processes new archives in parallel processes."""
    say = progress or (lambda msg: print(msg, file=sys.stderr))
    paths: list[Path] = []
    for root in archives:
        root = Path(root)
        if not root.exists():
            raise DatasetError(f"--archives {root}: no such file or folder")
        found = find_episodes(root)
        if not found:
            say(f"warning: no episodes (.mcap) under {root}")
        paths.extend(found)
    rejected: list[Rejected] = []

    def reject(p: Path, why: str) -> None:
        if strict:
            raise DatasetError(f"{why} (--strict: fix or remove the file)")
        say(f"warning: skipping {why}")
        rejected.append(Rejected(p, why))

    todo = []
    for p in paths:
        try:
            if not cache.cached(p):
                todo.append(p)
        except OSError as e:
            reject(p, f"{p}: cannot be read ({e.strerror})")
    skip = {r.path for r in rejected}
    if todo:
        say(f"processing {len(todo)} new episode(s) into {cache.root}")
        t0 = time.monotonic()
        cache_args = (cache.root, cache.frame_config, cache.image_size, cache.vtpm_config)
        if workers > 1 and len(todo) > 1:
            with ProcessPoolExecutor(
                pool_size(workers, len(todo)), initializer=child_of_parent
            ) as pool:
                futures = {pool.submit(_process_one, cache_args, str(p)): p for p in todo}
                for n, fut in enumerate(as_completed(futures), 1):
                    p = futures[fut]
                    try:
                        fut.result()
                    except (ArchiveError, EpisodeRejected) as e:
                        reject(p, str(e))
                        skip.add(p)
                    _progress(say, n, len(todo), t0)
        else:
            for n, p in enumerate(todo, 1):
                try:
                    cache.load(p)
                except (ArchiveError, EpisodeRejected) as e:
                    reject(p, str(e))
                    skip.add(p)
                _progress(say, n, len(todo), t0)
    episodes, other = [], 0
    for p in paths:
        if p in skip:
            continue
        try:
            ep = cache.load(p)
        except (ArchiveError, EpisodeRejected) as e:  # rejected on an earlier run
            reject(p, str(e))
            continue
        if task is not None and ep.meta.get("task") != task:
            other += 1
            continue
        episodes.append(ep)
    return EpisodeSet(episodes, rejected, other)


def _progress(say: Callable[[str], None], n: int, total: int, t0: float) -> None:
    if n == total or n % max(1, total // 20) == 0:
        rate = n / max(time.monotonic() - t0, 1e-9)
        eta = (total - n) / rate if rate > 0 else 0.0
        say(f"  processed {n}/{total} episodes ({rate:.1f}/s, ETA {eta:.0f} s)")


def fit_normalizer(episodes: Iterable[CachedEpisode]) -> Normalizer:
    """Per-embodiment min-max statistics over the episodes' valid actions, touch and joints."""

    def fields(ep: CachedEpisode) -> tuple[str, dict[str, np.ndarray]]:
        mask = np.asarray(ep["action_mask"])
        out = {
            "action": np.asarray(ep["action"])[mask],
            "tactile": np.asarray(ep["tactile"]),
            "proprio": np.asarray(ep["joints"]),
        }
        if ep.meta.get("scene"):  # a simulated episode: its privileged state too
            out["state"] = episode_state(ep)
        return ep.embodiment, out

    return Normalizer.fit(fields(e) for e in episodes)


def episode_state(ep: CachedEpisode) -> np.ndarray:
    """(T, 12) privileged state of every frame of a simulated episode (DatasetError if real)."""
    try:
        cup, bowl = scene_points(ep.meta.get("scene") or {})
    except ValueError as e:
        raise DatasetError(f"{ep.meta.get('source', ep.directory)}: {e}; the privileged-state "
                           "policy trains on simulated robot episodes only") from None  # fmt: skip
    return privileged_state(np.asarray(ep["wrist"]), cup, bowl)


class UVTADataset(Dataset):
    """Normalised samples (one per frame with a real first action) from processed episodes.

    With `state`, each sample also has the privileged state (uvta.training.privileged) of its
    frame; every episode must then be a simulated one. With `obs_steps` n > 1 the observation
    fields (image, tactile, proprio, state) hold n frames `obs_stride` apart, ending with the
    sample's own, on an axis after the batch's; frames before the episode's first repeat it."""

    def __init__(
        self,
        episodes: list[CachedEpisode],
        normalizer: Normalizer,
        state: bool = False,
        obs_steps: int = 1,
        obs_stride: int = 1,
    ) -> None:
        if not episodes:
            raise DatasetError("no episodes to train on")
        self.episodes = episodes
        # Frame offsets of the history, oldest first; None: the present frame only.
        back = obs_stride * np.arange(obs_steps - 1, -1, -1, dtype=np.int64)
        self.history_offsets = back if obs_steps > 1 else None
        self.normalizer = normalizer
        self.states = [episode_state(ep) for ep in episodes] if state else None
        eps, frames = [], []
        for i, ep in enumerate(episodes):
            ok = np.flatnonzero(np.asarray(ep["action_mask"])[:, 0])
            eps.append(np.full(len(ok), i, np.int32))
            frames.append(ok.astype(np.int64))
        self.episode_of = np.concatenate(eps)
        self.frame_of = np.concatenate(frames)
        emb = np.array([EMBODIMENT_ID[e.embodiment] for e in episodes], np.int64)
        self.embodiment_of = emb[self.episode_of]

    @classmethod
    def for_model(
        cls, episodes: list[CachedEpisode], normalizer: Normalizer, model: ModelConfig
    ) -> UVTADataset:
        """The samples a model of this config trains on: its privileged state, its history."""
        return cls(episodes, normalizer, state=model.vision_encoder == "state",
                   obs_steps=model.obs_steps, obs_stride=model.obs_stride)  # fmt: skip

    def __len__(self) -> int:
        return len(self.frame_of)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        batch = self.__getitems__([i])
        return {k: v[0] for k, v in batch.items()}

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        idx = np.asarray(indices, np.int64)
        n = len(idx)
        out: dict[str, Any] = {}
        order = np.argsort(self.episode_of[idx], kind="stable")
        pos = np.empty(n, np.int64)
        pos[order] = np.arange(n)
        parts: dict[str, list[np.ndarray]] = {}
        for e in np.unique(self.episode_of[idx]):
            sel = idx[order][self.episode_of[idx[order]] == e]
            ep, f = self.episodes[e], self.frame_of[sel]
            emb = ep.embodiment
            norm = self.normalizer.normalize
            # The observation fields' frames: (k,) or, with a history, (k, obs_steps).
            back = self.history_offsets
            fo = f if back is None else np.maximum(f[:, None] - back, 0)
            parts.setdefault("image", []).append(ep["images"][fo])
            parts.setdefault("tactile", []).append(norm(emb, "tactile", ep["tactile"][fo]))
            parts.setdefault("proprio", []).append(norm(emb, "proprio", ep["joints"][fo]))
            parts.setdefault("action", []).append(norm(emb, "action", ep["action"][f]))
            parts.setdefault("action_mask", []).append(ep["action_mask"][f])
            tt = ep["tactile_target"][f]
            parts.setdefault("tactile_target", []).append(norm(emb, "tactile", tt))
            parts.setdefault("tactile_mask", []).append(ep["tactile_mask"][f])
            if self.states is not None:
                parts.setdefault("state", []).append(norm(emb, "state", self.states[e][fo]))
        for k, v in parts.items():
            out[k] = torch.from_numpy(np.concatenate(v)[pos])  # back to the asked order
        out["embodiment"] = torch.from_numpy(self.embodiment_of[idx])
        return out


def collate_batch(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """DataLoader collate for `UVTADataset`: the dataset already returns whole batches."""
    return batch


__all__ = ["EMBODIMENT_ID", "DatasetError", "EpisodeSet", "Rejected", "UVTADataset",
           "collate_batch", "episode_state", "fit_normalizer", "load_episodes"]  # fmt: skip
