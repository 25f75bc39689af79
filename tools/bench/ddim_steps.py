"""DDIM's step count against held-out action error: does the deployed 16-step sampler lose
anything to sampling all 50 training steps, and is its first clean estimate just clipped
noise?

    python tools/bench/ddim_steps.py --policy RUN/policy [--steps 16,50] [--frames 256]

The held-out robot episodes are the run's own (its manifest); the error is
uvta.training.evaluate's, on the same sampling noise for every step count. The first reverse
step starts at the last training step, where the signal scale sqrt(alpha_bar) is about 1e-3:
the share of the first clean-chunk estimate that the [-1, 1] clip cuts says how much of it is
noise divided by that scale (a share near 1 would be clipped noise). A model that predicts the
clean chunk (prediction_type "sample", the cpu recipe) gives that estimate directly.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import torch

from uvta.training.cache import EpisodeCache
from uvta.training.checkpoint import load_checkpoint
from uvta.training.dataset import UVTADataset, load_episodes
from uvta.training.diffusion import ddim_timesteps
from uvta.training.evaluate import heldout_action_error
from uvta.training.frames import FrameConfig
from uvta.training.model import UVTAPolicy


def first_step_clipped(model: UVTAPolicy, batch: dict[str, torch.Tensor]) -> float:
    """Share of the first DDIM step's clean estimate outside [-1, 1] before the clip."""
    cfg = model.cfg
    cond = model.encode(batch["image"], batch["tactile"], batch.get("proprio"), batch.get("state"))
    g = torch.Generator().manual_seed(0)
    x = torch.randn((cond.shape[0], cfg.horizon, cfg.action_dim), generator=g)
    t = ddim_timesteps(cfg.train_diffusion_steps, cfg.inference_steps)[0]
    a_t = model.noise.alpha_bar[t].float()
    out = model.unet(x, torch.full((cond.shape[0],), t, dtype=torch.long), cond)
    x0 = out if cfg.prediction_type == "sample" else (x - (1 - a_t).sqrt() * out) / a_t.sqrt()
    return float((x0.abs() > 1).float().mean())


def main(argv: list[str] | None = None) -> int:
    """Print the held-out error per step count and the first step's clipped share."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", type=Path, required=True)
    p.add_argument("--steps", default="16,50", help="DDIM step counts to compare (16,50)")
    p.add_argument("--frames", type=int, default=256, help="held-out frames scored (256)")
    p.add_argument("--cache", type=Path, help="processed-episode cache")
    args = p.parse_args(argv)
    ck = load_checkpoint(args.policy, with_training_state=False)
    held = [Path(r["source"]) for r in ck.manifest["episodes"] if r["split"] == "heldout"]
    if not held:
        p.error(f"{args.policy}: its run held out no robot episodes")
    cache = EpisodeCache(args.cache, FrameConfig(horizon=ck.config.model.horizon),
                         ck.config.model.image_size)  # fmt: skip
    episodes = load_episodes(held, cache, progress=lambda _m: None).episodes
    data = UVTADataset.for_model(episodes, ck.normalizer, ck.config.model)
    model = UVTAPolicy(ck.config.model)
    model.load_state_dict(ck.ema_state)
    model.eval()
    with torch.no_grad():
        batch = data.__getitems__(list(range(0, len(data), max(1, len(data) // 64))))
        clipped = first_step_clipped(model, batch)
    print(f"{len(held)} held-out episodes, {len(data)} frames; first DDIM step: "
          f"{100 * clipped:.1f}% of the clean estimate clipped")  # fmt: skip
    for n in (int(v) for v in args.steps.split(",")):
        model.cfg = dataclasses.replace(ck.config.model, inference_steps=n)
        err = heldout_action_error(model, data, args.frames)
        print(f"{n:>3} DDIM steps: action error {err.normalised_mse:.4f} (norm.), wrist "
              f"{err.wrist_mm:.1f} mm, joints {err.joints_rad:.3f} rad; shuffled inputs "
              f"{err.shuffled_mse:.4f}", flush=True)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
