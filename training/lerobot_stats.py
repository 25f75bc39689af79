"""Feature statistics in LeRobot's form: per episode, then pooled over the dataset.

LeRobot normalises with these (mean/std, min/max or the 1 % and 99 % quantiles, per policy),
so they follow its definitions: per-dimension min, max, mean, std, count and the quantiles
q01, q10, q50, q90, q99 over an episode's frames; video features per channel in [0, 1], shape
(3, 1, 1), from evenly spaced frames (all of them under 100) and every k-th pixel of large
frames. Pooling weights by frame count: the mean of means, the pooled variance, the extreme
min and max; quantiles are the count-weighted mean of the episodes' (LeRobot does the same).
"""

from __future__ import annotations

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
Stats = dict[str, np.ndarray]


def _qkey(q: float) -> str:
    return f"q{round(q * 100):02d}"


def feature_stats(values: np.ndarray) -> Stats:
    """Statistics of (N,) or (N, D) frame values over the frames (axis 0)."""
    x = values.reshape(len(values), -1)
    out: Stats = {
        "min": x.min(0),
        "max": x.max(0),
        "mean": x.mean(0, dtype=np.float64),
        "std": x.std(0, dtype=np.float64),
        "count": np.array([len(x)], np.int64),
    }
    for q in QUANTILES:
        out[_qkey(q)] = np.quantile(x, q, axis=0)
    return out


def sample_count(n: int) -> int:
    """Frames of an n-frame episode that image statistics look at (LeRobot's rule)."""
    return n if n < 100 else max(100, min(int(n**0.75), 10000))


def _hist_quantile(hist: np.ndarray, q: float) -> float:
    """np.quantile's linear quantile of the values a 256-bin histogram counts."""
    cum = np.cumsum(hist)
    pos = q * (cum[-1] - 1)
    lo = int(np.floor(pos))
    a = np.searchsorted(cum, lo, side="right")
    b = np.searchsorted(cum, min(lo + 1, cum[-1] - 1), side="right")
    return float(a + (pos - lo) * (b - a))


def image_stats(frames: np.ndarray, batch: int = 64) -> Stats:
    """Per-channel statistics in [0, 1], shape (3, 1, 1), of (N, 3, H, W) uint8 frames.

    Pixels are uint8, so a histogram per channel gives every statistic exactly without
    holding the sampled pixels (a long episode samples over a thousand frames)."""
    n = len(frames)
    pick = np.round(np.linspace(0, n - 1, sample_count(n))).astype(int)
    step = max(frames.shape[2:]) // 150 if max(frames.shape[2:]) >= 300 else 1
    hist = np.zeros((3, 256), np.int64)
    for i in range(0, len(pick), batch):
        part = np.asarray(frames[pick[i : i + batch]])[:, :, ::step, ::step]
        for c in range(3):
            hist[c] += np.bincount(part[:, c].reshape(-1), minlength=256)
    v = np.arange(256, dtype=np.float64)
    count = hist.sum(1)
    mean = (hist * v).sum(1) / count
    out: Stats = {
        "min": np.array([np.flatnonzero(h)[0] for h in hist], np.float64),
        "max": np.array([np.flatnonzero(h)[-1] for h in hist], np.float64),
        "mean": mean,
        "std": np.sqrt((hist * (v[None] - mean[:, None]) ** 2).sum(1) / count),
    }
    for q in QUANTILES:
        out[_qkey(q)] = np.array([_hist_quantile(h, q) for h in hist])
    out = {k: (x / 255.0).reshape(3, 1, 1) for k, x in out.items()}
    out["count"] = np.array([len(pick)], np.int64)
    return out


def aggregate(episodes: list[Stats]) -> Stats:
    """Dataset statistics from per-episode ones (count-weighted)."""
    counts = np.array([float(s["count"][0]) for s in episodes])
    total = counts.sum()
    mean0 = np.asarray(episodes[0]["mean"])
    w = counts.reshape(-1, *([1] * mean0.ndim))
    means = np.stack([np.asarray(s["mean"], np.float64) for s in episodes])
    var = np.stack([np.asarray(s["std"], np.float64) ** 2 for s in episodes])
    mean = (means * w).sum(0) / total
    out: Stats = {
        "min": np.min(np.stack([np.asarray(s["min"]) for s in episodes]), 0),
        "max": np.max(np.stack([np.asarray(s["max"]) for s in episodes]), 0),
        "mean": mean,
        "std": np.sqrt(((var + (means - mean) ** 2) * w).sum(0) / total),
        "count": np.array([int(total)], np.int64),
    }
    for q in QUANTILES:
        k = _qkey(q)
        out[k] = (np.stack([np.asarray(s[k], np.float64) for s in episodes]) * w).sum(0) / total
    return out


__all__ = ["QUANTILES", "Stats", "aggregate", "feature_stats", "image_stats", "sample_count"]
