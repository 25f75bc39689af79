"""Exponential moving average of model weights, with diffusion_policy's warm-up schedule.

decay(step) = 1 - (1 + step / inv_gamma) ** -power, clipped to [min_decay, max_decay], where
step counts optimisation steps past `update_after_step`; the first update copies the weights
(decay 0). With power 0.75 the decay passes 0.999 after about 10 k steps and reaches the
0.9999 cap after about 215 k. Floating-point parameters are averaged; integer buffers
and parameters that do not train are copied.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from torch import nn


def ema_decay(
    step: int,
    power: float = 0.75,
    inv_gamma: float = 1.0,
    min_decay: float = 0.0,
    max_decay: float = 0.9999,
    update_after_step: int = 0,
) -> float:
    """The averaging weight of the old EMA value at optimisation step `step` (0-based)."""
    n = max(0, step - update_after_step - 1)
    if n <= 0:
        return 0.0
    value = 1.0 - (1.0 + n / inv_gamma) ** -power
    return max(min_decay, min(value, max_decay))


class EMA:
    """Keeps `self.model`, an averaged copy of a model; call `update(model)` after each step."""

    def __init__(
        self,
        model: nn.Module,
        power: float = 0.75,
        inv_gamma: float = 1.0,
        min_decay: float = 0.0,
        max_decay: float = 0.9999,
        update_after_step: int = 0,
    ) -> None:
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.settings = {
            "power": power,
            "inv_gamma": inv_gamma,
            "min_decay": min_decay,
            "max_decay": max_decay,
            "update_after_step": update_after_step,
        }
        self.step = 0  # optimisation steps seen so far
        self.last_decay = 0.0

    def decay(self, step: int | None = None) -> float:
        """The decay used at `step` (default: the next update's)."""
        return ema_decay(self.step if step is None else step, **self.settings)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        """Fold the current weights of `model` (same architecture) into the average."""
        d = self.decay()
        ours = dict(self.model.named_parameters())
        for name, p in model.named_parameters():
            avg = ours[name]
            if p.requires_grad and avg.is_floating_point():
                avg.lerp_(p.detach().to(avg.dtype), 1.0 - d)
            else:
                avg.copy_(p.detach())
        ours_b = dict(self.model.named_buffers())
        for name, b in model.named_buffers():
            ours_b[name].copy_(b)
        self.last_decay = d
        self.step += 1

    def state_dict(self) -> dict[str, Any]:
        """Averaged weights, step counter and settings, for an exact resume."""
        return {"model": self.model.state_dict(), "step": self.step,
                "last_decay": self.last_decay, "settings": dict(self.settings)}  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` returned (the settings must match)."""
        if state["settings"] != self.settings:
            raise ValueError(f"EMA settings differ: saved {state['settings']}, now {self.settings}")
        self.model.load_state_dict(state["model"])
        self.step = int(state["step"])
        self.last_decay = float(state["last_decay"])
