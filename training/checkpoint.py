"""Checkpoints: a folder per save, safe to load, complete enough to resume exactly.

```
<run>/checkpoints/epoch_0010/
  model.safetensors      training weights
  ema.safetensors        EMA weights (what evaluation, export and the policy runner use)
  config.toml            the run's configuration
  normalizer.json        min-max statistics of both embodiments
  manifest.json          the dataset: every episode (source, content hash, embodiment, frames)
  trainer.pt             optimiser, scheduler, EMA step, RNG states, epoch and step
<run>/policy/            the latest EMA export: model.safetensors + config, stats, manifest
```
Weights are safetensors (no code runs on load); `trainer.pt` holds only tensors and plain
containers and is read with `torch.load(weights_only=True)`. A folder is written under a
temporary name and renamed when complete, so a crash never leaves a half checkpoint.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from uvta.training.config import RunConfig, load_config
from uvta.training.normalizer import Normalizer

CHECKPOINTS, POLICY = "checkpoints", "policy"


class CheckpointError(Exception):
    """A checkpoint folder that cannot be used: one line naming it and what is wrong."""


@dataclass
class Checkpoint:
    """What a checkpoint or policy folder holds."""

    directory: Path
    config: RunConfig
    normalizer: Normalizer
    manifest: dict[str, Any]
    ema_state: dict[str, torch.Tensor]
    model_state: dict[str, torch.Tensor] | None  # absent in a policy export
    trainer_state: dict[str, Any] | None  # absent in a policy export


def _contiguous(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in state.items()}


def save_checkpoint(
    target: Path,
    config: RunConfig,
    normalizer: Normalizer,
    manifest: dict[str, Any],
    ema_state: dict[str, torch.Tensor],
    model_state: dict[str, torch.Tensor] | None = None,
    trainer_state: dict[str, Any] | None = None,
) -> Path:
    """Write one checkpoint (or, without model/trainer state, a policy export) atomically."""
    target = Path(target)
    tmp = target.with_name(f".{target.name}.writing")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file(_contiguous(ema_state), str(tmp / "ema.safetensors"))
    if model_state is not None:
        save_file(_contiguous(model_state), str(tmp / "model.safetensors"))
    if trainer_state is not None:
        torch.save(trainer_state, tmp / "trainer.pt")
    (tmp / "config.toml").write_text(config.to_toml())
    (tmp / "normalizer.json").write_text(json.dumps(normalizer.to_dict()))
    (tmp / "manifest.json").write_text(json.dumps(manifest, indent=1))
    old = target.with_name(f".{target.name}.old")
    if target.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(target, old)
    os.replace(tmp, target)
    shutil.rmtree(old, ignore_errors=True)
    return target


def load_checkpoint(directory: Path | str, with_training_state: bool = True) -> Checkpoint:
    """Read a checkpoint or policy folder; raises CheckpointError with a one-line reason."""
    d = Path(directory)
    need = ["ema.safetensors", "config.toml", "normalizer.json", "manifest.json"]
    missing = [n for n in need if not (d / n).is_file()]
    if missing:
        raise CheckpointError(f"{d}: not a checkpoint (missing {', '.join(missing)})")
    try:
        config = load_config(d / "config.toml")
        normalizer = Normalizer.from_dict(json.loads((d / "normalizer.json").read_text()))
        manifest = json.loads((d / "manifest.json").read_text())
        ema = load_file(str(d / "ema.safetensors"))
        model = trainer = None
        if with_training_state and (d / "model.safetensors").is_file():
            model = load_file(str(d / "model.safetensors"))
        if with_training_state and (d / "trainer.pt").is_file():
            trainer = torch.load(d / "trainer.pt", weights_only=True, map_location="cpu")
    except (OSError, ValueError, KeyError, RuntimeError, SafetensorError) as e:
        raise CheckpointError(f"{d}: cannot be read ({type(e).__name__}: {e})") from None
    return Checkpoint(d, config, normalizer, manifest, ema, model, trainer)


def latest_checkpoint(run_dir: Path | str) -> Path | None:
    """The newest complete checkpoint folder of a run, or None."""
    root = Path(run_dir) / CHECKPOINTS
    found = sorted(p for p in root.glob("epoch_*") if (p / "ema.safetensors").is_file())
    return found[-1] if found else None


__all__ = ["CHECKPOINTS", "POLICY", "Checkpoint", "CheckpointError", "latest_checkpoint",
           "load_checkpoint", "save_checkpoint"]  # fmt: skip
