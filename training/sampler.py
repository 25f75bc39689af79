"""Co-training sampler: equal probability mass for human and robot samples, with replacement.

The paper's recipe (Section IV-D): a weighted random sampler over the union of both
datasets, so that their different sizes do not set the mixture. torch's
`WeightedRandomSampler` has no notion of ranks; this one draws the same epoch-seeded stream
on every rank and gives each rank its own slice, so DDP ranks see disjoint samples.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import Sampler


def balanced_weights(embodiment_of: np.ndarray) -> torch.Tensor:
    """Per-sample weights giving each embodiment present the same total mass."""
    emb = np.asarray(embodiment_of)
    w = np.zeros(len(emb), np.float64)
    kinds = np.unique(emb)
    for k in kinds:
        sel = emb == k
        w[sel] = 1.0 / (len(kinds) * sel.sum())
    return torch.from_numpy(w)


class BalancedSampler(Sampler[int]):
    """`num_samples` draws per epoch (default: the dataset size), split across ranks."""

    def __init__(
        self,
        embodiment_of: np.ndarray,
        num_samples: int | None = None,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
    ) -> None:
        self.weights = balanced_weights(embodiment_of)
        total = num_samples if num_samples is not None else len(self.weights)
        self.per_rank = total // world_size
        self.seed, self.rank, self.world_size = seed, rank, world_size
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        """Draw a new stream for `epoch` (call before iterating, as with DistributedSampler)."""
        self.epoch = epoch

    def __len__(self) -> int:
        return self.per_rank

    def __iter__(self) -> Iterator[int]:
        g = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch)
        draws = torch.multinomial(self.weights, self.per_rank * self.world_size, True, generator=g)
        return iter(draws[self.rank :: self.world_size].tolist())


__all__ = ["BalancedSampler", "balanced_weights"]
