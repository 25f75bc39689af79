"""Training-data throughput: samples/s through a PyTorch DataLoader, cache vs raw MCAP.

    python tools/bench/loader.py [--archives DIR...] [--seconds 10] [--batch 250] [--workers 2]

Both paths serve the same samples (normalised image, touch, action chunk, masks) with the
co-training sampler. "raw MCAP" is what a loader without a cache does: it opens the archives,
resamples them once at start-up, then decodes and resizes the JPEG of every sample it serves
(the per-epoch video decoding of peers); "cache" reads the processed episodes
(uvta.training.cache) through memory maps, a batch at a time. Start-up (reading the archives,
processing into the cache) is timed apart from the steady rate. Without --archives, simulated
robot episodes are written to a temporary folder first. Target: >= 2000 samples/s from the
cache on 2 cores at 224x224.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from uvta.archive.layout import find_episodes
from uvta.sim.robot_episodes import RobotSimOptions, session_metadata, write_robot_episode
from uvta.training.cache import EpisodeCache, square_rgb
from uvta.training.dataset import EMBODIMENT_ID, UVTADataset, collate_batch, fit_normalizer
from uvta.training.dataset import load_episodes as load_cached
from uvta.training.frames import FrameConfig, episode_frames
from uvta.training.normalizer import Normalizer
from uvta.training.sampler import BalancedSampler
from uvta.training.streams import read_streams


class RawMcapDataset(Dataset):
    """Samples straight from the archives: streams resampled once, JPEGs decoded per sample."""

    def __init__(self, paths: list[Path], normalizer: Normalizer, size: int) -> None:
        self.size, self.normalizer = size, normalizer
        self.items: list[tuple[str, list[bytes], object]] = []
        index = []
        for p in paths:
            s = read_streams(p)
            for span in episode_frames(s, FrameConfig()).spans:
                k = len(self.items)
                self.items.append((s.embodiment, s.images, span))
                ok = np.flatnonzero(span.action_mask[:, 0])
                index += [(k, int(f)) for f in ok]
        self.index = index
        self.embodiment_of = np.array([EMBODIMENT_ID[self.items[k][0]] for k, _ in index])

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        k, f = self.index[i]
        emb, images, span = self.items[k]
        jpeg = images[span.image_index[f]]  # type: ignore[attr-defined]
        bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        n = self.normalizer.normalize
        return {
            "image": torch.from_numpy(square_rgb(bgr, self.size)),
            "tactile": torch.from_numpy(n(emb, "tactile", span.tactile[f])),  # type: ignore[attr-defined]
            "action": torch.from_numpy(n(emb, "action", span.action[f])),  # type: ignore[attr-defined]
            "action_mask": torch.from_numpy(span.action_mask[f]),  # type: ignore[attr-defined]
            "embodiment": torch.tensor(EMBODIMENT_ID[emb]),
        }


def _rate(loader: DataLoader, seconds: float) -> tuple[float, int]:
    """Samples/s over about `seconds` after the first batch (workers started)."""
    it = iter(loader)
    next(it)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            continue
        n += len(b["embodiment"])
    return n / (time.perf_counter() - t0), n


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--archives", nargs="*", type=Path, help="archive folders (default: simulated)")
    p.add_argument("--episodes", type=int, default=6, help="simulated robot episodes (6)")
    p.add_argument("--seconds", type=float, default=10.0, help="measuring time per path (10)")
    p.add_argument("--batch", type=int, default=250, help="batch size (250, the paper's)")
    p.add_argument("--workers", type=int, default=2, help="DataLoader workers (2)")
    p.add_argument("--image-size", type=int, default=224, help="training image size (224)")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="uvta-loader-") as tmp:
        roots = args.archives
        if not roots:
            roots = [Path(tmp) / "archives"]
            print(f"writing {args.episodes} simulated robot episodes of 8 s...", file=sys.stderr)
            for i in range(args.episodes):
                o = RobotSimOptions(seed=i, duration_s=8.0)
                path = roots[0] / f"bench_{i}.mcap"
                write_robot_episode(path, o, session_metadata(o, "bench", path.stem, "bench", ""))
        paths = [e for r in roots for e in find_episodes(r)]
        cache = EpisodeCache(Path(tmp) / "cache", image_size=args.image_size)
        t0 = time.perf_counter()
        found = load_cached(roots, cache, progress=lambda _m: None)
        t_cache_build = time.perf_counter() - t0
        norm = fit_normalizer(found.episodes)
        cached = UVTADataset(found.episodes, norm)
        t0 = time.perf_counter()
        raw = RawMcapDataset(paths, norm, args.image_size)
        t_raw_open = time.perf_counter() - t0
        common = {"batch_size": args.batch, "num_workers": args.workers,
                  "persistent_workers": args.workers > 0}  # fmt: skip
        rates = {}
        for name, ds, collate in (("raw MCAP", raw, None), ("cache", cached, collate_batch)):
            loader = DataLoader(ds, sampler=BalancedSampler(ds.embodiment_of, len(ds) * 100),
                                collate_fn=collate, **common)  # fmt: skip
            rates[name] = _rate(loader, args.seconds)
    frames = sum(e.frames for e in found.episodes)
    print(f"\n{len(paths)} episodes, {frames} frames, image {args.image_size}, batch {args.batch},"
          f" {args.workers} workers, torch {torch.__version__}")  # fmt: skip
    print(
        f"  start-up: raw MCAP open + resample {t_raw_open:.1f} s; "
        f"cache processing (first run only) {t_cache_build:.1f} s"
    )
    print(f"  {'path':<12}{'samples/s':>12}{'samples':>10}")
    for name, (rate, n) in rates.items():
        print(f"  {name:<12}{rate:>12.0f}{n:>10}")
    ratio = rates["cache"][0] / max(rates["raw MCAP"][0], 1e-9)
    print(
        f"  cache / raw MCAP: {ratio:.1f}x; target >= 2000 samples/s from the cache: "
        f"{'met' if rates['cache'][0] >= 2000 else 'MISSED'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
