"""What a training run must save to resume exactly, and putting it back.

A checkpoint (uvta.training.checkpoint) holds the training and EMA weights; this adds the rest of
the run's state: optimiser and learning-rate schedule, the EMA step, the RNG streams (the
global one and the generator that draws diffusion noise and steps), epoch and step. Epochs
are sampled from an epoch-seeded stream (uvta.training.sampler), so that is all a resumed run
needs to take the same next step as an uninterrupted one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from uvta.training.checkpoint import (
    CHECKPOINTS,
    POLICY,
    CheckpointError,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from uvta.training.config import RunConfig
from uvta.training.ema import EMA
from uvta.training.model import UVTAPolicy
from uvta.training.normalizer import Normalizer


@dataclass
class RunState:
    """The live objects of a training run whose state a checkpoint keeps."""

    model: UVTAPolicy
    ema: EMA
    optimizer: torch.optim.Optimizer
    scheduler: Any  # torch.optim.lr_scheduler.LRScheduler
    noise: torch.Generator  # draws the diffusion noise and steps


def save_run(
    out: Path,
    config: RunConfig,
    normalizer: Normalizer,
    manifest: dict[str, Any],
    state: RunState,
    epoch: int,
    step: int,
) -> tuple[Path, Path]:
    """Write `out/checkpoints/epoch_NNNN` and refresh the EMA export `out/policy`."""
    trainer = {
        "epoch": epoch,
        "step": step,
        "optimizer": state.optimizer.state_dict(),
        "scheduler": state.scheduler.state_dict(),
        "ema_step": state.ema.step,
        "ema_last_decay": state.ema.last_decay,
        "rng_cpu": torch.get_rng_state(),
        "rng_noise": state.noise.get_state(),
    }
    ema = state.ema.model.state_dict()
    ckpt = save_checkpoint(
        out / CHECKPOINTS / f"epoch_{epoch:04d}",
        config,
        normalizer,
        manifest,
        ema,
        state.model.state_dict(),
        trainer,
    )
    policy = save_checkpoint(out / POLICY, config, normalizer, manifest, ema)
    return ckpt, policy


def _same_data(a: dict[str, Any], b: dict[str, Any]) -> bool:
    def key(m: dict[str, Any]) -> list[str]:
        return sorted(r["digest"] + r["split"] for r in m["episodes"])

    return key(a) == key(b)


def resume_run(out: Path, manifest: dict[str, Any], state: RunState) -> tuple[int, int, Path]:
    """Load the newest checkpoint of `out` into `state`; returns (epoch, step, its folder)."""
    path = latest_checkpoint(out)
    if path is None:
        raise CheckpointError(f"--resume: no checkpoint under {out / CHECKPOINTS}")
    ck = load_checkpoint(path)
    if ck.model_state is None or ck.trainer_state is None:
        raise CheckpointError(f"{path}: has no training state to resume from")
    if not _same_data(manifest, ck.manifest):
        raise CheckpointError(
            f"{path}: the dataset differs from the one this run trained on; "
            "resume with the same --archives, or start a new --out"
        )
    state.model.load_state_dict(ck.model_state)
    state.ema.model.load_state_dict(ck.ema_state)
    t = ck.trainer_state
    state.ema.step, state.ema.last_decay = int(t["ema_step"]), float(t["ema_last_decay"])
    state.optimizer.load_state_dict(t["optimizer"])
    state.scheduler.load_state_dict(t["scheduler"])
    torch.set_rng_state(t["rng_cpu"])
    state.noise.set_state(t["rng_noise"])
    return int(t["epoch"]), int(t["step"]), path


__all__ = ["RunState", "resume_run", "save_run"]
