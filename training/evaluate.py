"""Held-out action error: how far sampled robot action chunks land from the recorded ones.

The policy samples a chunk (DDIM) for held-out robot frames; the error is measured over the
real steps of each chunk, in the robot's normalised units (all 31 dims, the scale the model
is trained on) and in physical units (wrist translation mm, joint angles rad). Sampling is
seeded, so two models are compared on the same noise.

The same frames are scored a second time with every frame's observation (image, touch,
proprioception) taken from another held-out frame: a policy that has learned to use what it
sees and feels gets worse, one that only reproduces the average motion does not. The gap
says whether an ablation's inputs matter at all in a given run.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from uvta.training.dataset import UVTADataset
from uvta.training.frames import WRIST_DIM
from uvta.training.model import UVTAPolicy


@dataclass(frozen=True)
class ActionError:
    """Mean errors over the real steps of the evaluated chunks."""

    frames: int
    normalised_mse: float  # all 31 dims, robot-normalised units
    wrist_mm: float  # RMS wrist translation error
    joints_rad: float  # RMS joint angle error
    shuffled_mse: float  # normalised_mse with the observations shuffled between frames

    def as_dict(self) -> dict[str, float]:
        """Plain values for logs and reports."""
        return {
            "frames": self.frames,
            "normalised_mse": self.normalised_mse,
            "wrist_mm": self.wrist_mm,
            "joints_rad": self.joints_rad,
            "shuffled_mse": self.shuffled_mse,
        }


@torch.no_grad()
def _squared_errors(
    model: UVTAPolicy,
    dataset: UVTADataset,
    targets: list[int],
    observations: list[int],
    batch_size: int,
    seed: int,
    device: torch.device | str,
) -> tuple[float, float, float, int]:
    """Sums of squared errors (normalised, wrist m^2, joint rad^2) over real steps, and steps.

    Frame targets[i] is scored on a chunk sampled from frame observations[i]'s inputs.
    """
    gen = torch.Generator(device=device).manual_seed(seed)
    sq_norm = sq_wrist = sq_joint = 0.0
    steps = 0
    for i in range(0, len(targets), batch_size):
        b = dataset.__getitems__(targets[i : i + batch_size])
        b = {k: v.to(device) for k, v in b.items()}
        obs = b
        if observations[i : i + batch_size] != targets[i : i + batch_size]:
            obs = dataset.__getitems__(observations[i : i + batch_size])
            obs = {k: v.to(device) for k, v in obs.items()}
        pred = model.sample(obs["image"], obs["tactile"], obs["proprio"], generator=gen,
                            state=obs.get("state"))  # fmt: skip
        mask = b["action_mask"].to(pred.dtype)
        target = b["action"]
        sq_norm += float((((pred - target) ** 2).mean(-1) * mask).sum())
        raw_p = dataset.normalizer.unnormalize("robot", "action", pred)
        raw_t = dataset.normalizer.unnormalize("robot", "action", target)
        sq_wrist += float((((raw_p[..., :3] - raw_t[..., :3]) ** 2).sum(-1) * mask).sum())
        sq_joint += float(
            (((raw_p[..., WRIST_DIM:] - raw_t[..., WRIST_DIM:]) ** 2).mean(-1) * mask).sum()
        )
        steps += int(mask.sum())
    return sq_norm, sq_wrist, sq_joint, max(steps, 1)


@torch.no_grad()
def heldout_action_error(
    model: UVTAPolicy,
    dataset: UVTADataset,
    max_frames: int = 512,
    batch_size: int = 64,
    seed: int = 0,
    device: torch.device | str = "cpu",
) -> ActionError:
    """Sample chunks for up to `max_frames` frames of `dataset` (evenly spread) and score them,
    then score them again on shuffled observations (same sampling noise)."""
    n = len(dataset)
    pick = np.unique(np.linspace(0, n - 1, min(n, max_frames)).round().astype(np.int64))
    targets = pick.tolist()
    # A derangement (a rotation of a shuffled order), so no frame keeps its own observation.
    order = np.random.default_rng(seed).permutation(len(pick))
    shuffled = [0] * len(pick)
    for a, b in zip(order, np.roll(order, 1), strict=True):
        shuffled[a] = targets[b]
    model.eval()
    sq_norm, sq_wrist, sq_joint, steps = _squared_errors(
        model, dataset, targets, targets, batch_size, seed, device
    )
    sq_shuffled = _squared_errors(model, dataset, targets, shuffled, batch_size, seed, device)[0]
    return ActionError(
        frames=len(pick),
        normalised_mse=sq_norm / steps,
        wrist_mm=1000.0 * (sq_wrist / steps) ** 0.5,
        joints_rad=(sq_joint / steps) ** 0.5,
        shuffled_mse=sq_shuffled / steps if len(pick) > 1 else sq_norm / steps,
    )


__all__ = ["ActionError", "heldout_action_error"]
