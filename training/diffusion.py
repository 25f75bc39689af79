"""DDPM training noise and a deterministic DDIM sampler for action chunks.

Written here rather than taken from diffusers: the two schedules, the forward noising and
the DDIM update are a few dozen lines, against a large dependency whose defaults (its
"leading" timestep spacing, below) would have to be overridden anyway.

DDIM timesteps are spaced evenly over [0, T-1] and rounded ("linspace" spacing), so the first
reverse step is the last training step T-1 (49 of 50), the noise level that pure Gaussian
noise matches, and the last is 0. "Leading" spacing (step ratio T // n, counting up from 0)
starts at (n-1) * (T // n) = 45 for 50 / 16: the sampler would treat pure noise as a less
noisy x_45 it was never trained to denoise. "Trailing" spacing starts at 49 but ends at 2,
skipping the last, finest noise levels.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

#: (x_k, k) -> the model's output: the noise (prediction type "epsilon") or the clean
#: sample ("sample").
Denoiser = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
PREDICTION_TYPES = ("epsilon", "sample")


def make_betas(schedule: str, steps: int) -> torch.Tensor:
    """Noise variances beta_1..beta_T of a named schedule, float64, shape (steps,)."""
    if schedule == "squaredcos_cap_v2":
        # Nichol & Dhariwal's cosine schedule: alpha_bar(t) = cos^2(((t + s) / (1 + s)) pi/2).
        def alpha_bar(t: float) -> float:
            return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = [
            min(1.0 - alpha_bar((i + 1) / steps) / alpha_bar(i / steps), 0.999)
            for i in range(steps)
        ]
        return torch.tensor(betas, dtype=torch.float64)
    if schedule == "linear":
        return torch.linspace(1e-4, 0.02, steps, dtype=torch.float64)
    raise ValueError(f"unknown beta schedule {schedule!r}")


def ddim_timesteps(train_steps: int, inference_steps: int) -> list[int]:
    """Reverse-order DDIM timesteps from train_steps - 1 down to 0 (see the module docstring)."""
    if not 1 <= inference_steps <= train_steps:
        raise ValueError("inference_steps must be between 1 and train_steps")
    if inference_steps == 1:
        return [train_steps - 1]
    grid = torch.linspace(0, train_steps - 1, inference_steps, dtype=torch.float64)
    return [int(t) for t in grid.round().flip(0).tolist()]


class NoiseSchedule:
    """The forward process of DDPM and its DDIM reverse, for a given beta schedule."""

    def __init__(self, schedule: str = "squaredcos_cap_v2", steps: int = 50) -> None:
        self.steps = steps
        self.alpha_bar = torch.cumprod(1.0 - make_betas(schedule, steps), dim=0)

    def sample_steps(
        self, batch: int, device: torch.device, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """Diffusion steps k drawn uniformly from 0..T-1, shape (batch,), int64."""
        return torch.randint(0, self.steps, (batch,), device=device, generator=generator)

    def target(self, x0: torch.Tensor, eps: torch.Tensor, prediction_type: str) -> torch.Tensor:
        """What a model of `prediction_type` is trained to output for x_k = noised x0."""
        if prediction_type == "epsilon":
            return eps
        if prediction_type == "sample":
            return x0
        raise ValueError(f"unknown prediction type {prediction_type!r}")

    def add_noise(self, x0: torch.Tensor, eps: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """x_k = sqrt(alpha_bar_k) x0 + sqrt(1 - alpha_bar_k) eps, per sample k (B,)."""
        ab = self.alpha_bar.to(x0.device)[k].to(x0.dtype).view(-1, *([1] * (x0.dim() - 1)))
        return ab.sqrt() * x0 + (1.0 - ab).sqrt() * eps

    @torch.no_grad()
    def ddim_sample(
        self,
        denoise: Denoiser,
        shape: tuple[int, ...],
        inference_steps: int,
        *,
        device: torch.device | str = "cpu",
        generator: torch.Generator | None = None,
        clip_sample: bool = True,
        prediction_type: str = "epsilon",
    ) -> torch.Tensor:
        """Deterministic DDIM (eta = 0) from Gaussian noise drawn with `generator`.

        Each step forms the clean estimate x0 and the noise estimate eps from the model's
        output (one of them is the output, the other follows from x_k = sqrt(a) x0 +
        sqrt(1 - a) eps), clips x0 to [-1, 1] with `clip_sample`, and moves to the next level.
        For "sample" the noise is re-derived from the clipped x0, so the step stays on the
        line between the two."""
        if prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"unknown prediction type {prediction_type!r}")
        x = torch.randn(shape, device=device, generator=generator, dtype=torch.float32)
        ab = self.alpha_bar.to(torch.float32)
        ts = ddim_timesteps(self.steps, inference_steps)
        for i, t in enumerate(ts):
            a_t = ab[t]
            a_prev = ab[ts[i + 1]] if i + 1 < len(ts) else torch.tensor(1.0)
            k = torch.full((shape[0],), t, device=x.device, dtype=torch.long)
            out = denoise(x, k).float()
            if prediction_type == "epsilon":
                eps = out
                x0 = (x - (1.0 - a_t).sqrt() * eps) / a_t.sqrt()
                if clip_sample:
                    x0 = x0.clamp(-1.0, 1.0)
            else:
                x0 = out.clamp(-1.0, 1.0) if clip_sample else out
                eps = (x - a_t.sqrt() * x0) / (1.0 - a_t).sqrt()
            x = a_prev.sqrt() * x0 + (1.0 - a_prev).sqrt() * eps
        return x
