"""A FiLM-conditioned 1-D temporal U-Net that denoises an action chunk (its noise or its
clean value, as the model is configured).

The layout follows diffusion_policy's ConditionalUnet1D: every level has two residual
blocks whose GroupNorm+Mish convolutions are modulated (FiLM: per-channel scale and bias)
by the condition, i.e. the diffusion-step embedding joined to the observation vector. All
levels but the coarsest halve the length on the way down; the up path joins the skips of the
coarser levels and doubles the length back, so the finest level's output only feeds the
level below it (as in diffusion_policy, whose parameter count this matches).
"""

from __future__ import annotations

import math

import torch
from torch import nn


class StepEmbedding(nn.Module):
    """Sinusoidal embedding of the diffusion step followed by a small MLP."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        """(B,) integer steps -> (B, dim)."""
        angles = k.float()[:, None] * self.freqs[None, :]
        return self.mlp(torch.cat([angles.sin(), angles.cos()], dim=-1))


class ConvBlock(nn.Module):
    """Conv1d (same length) -> GroupNorm -> Mish."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2)
        self.norm = nn.GroupNorm(groups, c_out)
        self.act = nn.Mish()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, c_in, T) -> (B, c_out, T)."""
        return self.act(self.norm(self.conv(x)))


class FiLMResBlock(nn.Module):
    """Two conv blocks, the first's output scaled and shifted by the condition, plus a skip."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.first = ConvBlock(c_in, c_out, kernel, groups)
        self.second = ConvBlock(c_out, c_out, kernel, groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """(B, c_in, T), (B, cond_dim) -> (B, c_out, T)."""
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.first(x) * scale + bias
        return self.second(h) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """out = unet(x_k (B, T, C), k (B,), condition (B, cond_dim)), shape (B, T, C)."""

    def __init__(
        self,
        channels: int,
        cond_dim: int,
        widths: tuple[int, ...] = (256, 512, 1024),
        kernel: int = 5,
        groups: int = 8,
        step_dim: int = 256,
    ) -> None:
        super().__init__()
        self.step_embedding = StepEmbedding(step_dim)
        c = step_dim + cond_dim

        def block(a: int, b: int) -> FiLMResBlock:
            return FiLMResBlock(a, b, c, kernel, groups)

        last = len(widths) - 1
        ins = (channels, *widths[:-1])
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(zip(ins, widths, strict=True)):
            resample = nn.Conv1d(b, b, 3, stride=2, padding=1) if i < last else nn.Identity()
            self.down.append(nn.ModuleList([block(a, b), block(b, b), resample]))
        self.mid = nn.ModuleList([block(widths[-1], widths[-1]), block(widths[-1], widths[-1])])
        self.up = nn.ModuleList()
        for i in range(last, 0, -1):
            a, b = widths[i], widths[i - 1]
            grow = nn.ConvTranspose1d(b, b, 4, stride=2, padding=1)
            self.up.append(nn.ModuleList([block(2 * a, b), block(b, b), grow]))
        self.out = nn.Sequential(
            ConvBlock(widths[0], widths[0], kernel, groups), nn.Conv1d(widths[0], channels, 1)
        )

    def forward(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Denoise x (B, T, C) at steps k (B,) given the condition (B, cond_dim)."""
        c = torch.cat([self.step_embedding(k), cond], dim=-1)
        h = x.transpose(1, 2)
        skips = []
        for first, second, resample in self.down:
            h = second(first(h, c), c)
            skips.append(h)
            h = resample(h)
        for blk in self.mid:
            h = blk(h, c)
        for first, second, grow in self.up:
            h = torch.cat([h, skips.pop()], dim=1)
            h = grow(second(first(h, c), c))
        return self.out(h).transpose(1, 2)
