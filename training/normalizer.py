"""Min-max normalisation to [-1, 1], with separate statistics per embodiment.

Human and robot channels are scaled on their own statistics so both fill the same range
(paper, Section IV-D); the robot statistics decode the policy's output at deployment. The
6-D rotation of the wrist target is already bounded in [-1, 1] and is left as it is.
Statistics are plain lists in a JSON-able dict: saved beside the dataset and inside every
checkpoint.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from uvta.training.frames import WRIST_DIM

FIELDS = ("action", "tactile", "proprio", "state")  # state: simulated episodes only
_ROT6D = slice(3, WRIST_DIM)
_EPS = 1e-6  # a channel that never moves maps to 0 rather than dividing by ~0


@dataclass
class Range:
    """Per-dimension minimum and maximum of one field."""

    low: np.ndarray
    high: np.ndarray

    def scale_offset(self) -> tuple[np.ndarray, np.ndarray]:
        """(scale, offset) with normalised = x * scale + offset."""
        half = (self.high - self.low) / 2.0
        half = np.where(half > _EPS, half, 1.0)
        mid = (self.high + self.low) / 2.0
        return (1.0 / half).astype(np.float32), (-mid / half).astype(np.float32)


class Normalizer:
    """Per-embodiment min-max statistics of action, tactile and proprioception."""

    def __init__(self, stats: dict[str, dict[str, Range]]) -> None:
        self.stats = stats
        self._so = {e: {f: r.scale_offset() for f, r in fs.items()} for e, fs in stats.items()}

    @classmethod
    def fit(cls, samples: Iterable[tuple[str, dict[str, np.ndarray]]]) -> Normalizer:
        """Statistics from (embodiment, {field: (N, D) values}) pairs, valid entries only."""
        acc: dict[str, dict[str, list[np.ndarray]]] = {}
        for emb, fields in samples:
            for f, v in fields.items():
                if len(v):
                    acc.setdefault(emb, {}).setdefault(f, []).append(np.stack([v.min(0), v.max(0)]))
        stats: dict[str, dict[str, Range]] = {}
        for emb, fields in acc.items():
            stats[emb] = {}
            for f, parts in fields.items():
                both = np.stack(parts)
                r = Range(both[:, 0].min(0).astype(float), both[:, 1].max(0).astype(float))
                if f == "action":  # the 6-D rotation stays as it is
                    r.low[_ROT6D], r.high[_ROT6D] = -1.0, 1.0
                stats[emb][f] = r
        return cls(stats)

    @property
    def embodiments(self) -> list[str]:
        """Embodiments with statistics."""
        return sorted(self.stats)

    def normalize(self, embodiment: str, field: str, x: np.ndarray) -> np.ndarray:
        """Raw values -> [-1, 1] with `embodiment`'s statistics (numpy)."""
        scale, offset = self._so[embodiment][field]
        return (x * scale + offset).astype(np.float32, copy=False)

    def unnormalize(self, embodiment: str, field: str, x: torch.Tensor) -> torch.Tensor:
        """[-1, 1] -> raw values with `embodiment`'s statistics (torch, any device)."""
        scale, offset = self._so[embodiment][field]
        s = torch.as_tensor(scale, dtype=x.dtype, device=x.device)
        o = torch.as_tensor(offset, dtype=x.dtype, device=x.device)
        return (x - o) / s

    def to_dict(self) -> dict[str, Any]:
        """JSON-able statistics."""
        return {
            e: {f: {"low": r.low.tolist(), "high": r.high.tolist()} for f, r in fs.items()}
            for e, fs in self.stats.items()
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalizer:
        """Inverse of `to_dict`."""
        return cls(
            {
                e: {f: Range(np.asarray(r["low"]), np.asarray(r["high"])) for f, r in fs.items()}
                for e, fs in d.items()
            }
        )


__all__ = ["FIELDS", "Normalizer", "Range"]
