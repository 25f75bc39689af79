"""Peak memory of real training steps against uvta.training.memory's estimate (CPU).

    python tools/bench/train_memory.py [--cases tiny:16,full:1,full:2,full:4]

Each case (config:batch) runs in a fresh process: the UVTA model, AdamW and the EMA copy are
built, two optimisation steps run on a random batch of the config's shapes, and the peak
resident set size (ru_maxrss) is printed beside the estimate `uvta-train` refuses with.
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import subprocess
import sys

import torch


def _step(config_name: str, batch: int) -> None:
    from uvta.training.config import load_config
    from uvta.training.ema import EMA
    from uvta.training.model import UVTAPolicy
    from uvta.training.train import make_optimizer

    cfg = load_config(config_name)
    m = cfg.model
    model = UVTAPolicy(m)
    ema = EMA(model)
    opt = make_optimizer(model, cfg.train, torch.device("cpu"))
    h = m.horizon
    mask = torch.ones(batch, h, dtype=torch.bool)
    data = {
        "image": torch.randint(0, 256, (batch, 3, m.image_size, m.image_size), dtype=torch.uint8),
        "tactile": torch.rand(batch, m.tactile_dim),
        "action": torch.rand(batch, h, m.action_dim),
        "action_mask": mask,
        "tactile_target": torch.rand(batch, h, m.tactile_dim),
        "tactile_mask": mask.clone(),
        "proprio": torch.rand(batch, m.proprio_dim),
        "embodiment": torch.zeros(batch, dtype=torch.long),
    }
    for _ in range(2):
        model.loss(data)["loss"].backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
        ema.update(model)
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024)


def main() -> None:
    """Run each case in its own process and print measured and estimated peaks."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default="tiny:16,tiny:64,full:1,full:2,full:4")
    p.add_argument("--one", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.one:
        name, batch = args.one.split(":")
        _step(name, int(batch))
        return
    from uvta.training.config import load_config
    from uvta.training.memory import estimate

    print(f"{'case':<10}{'measured GB':>12}{'estimate GB':>12}{'params M':>10}")
    for case in args.cases.split(","):
        name, batch = case.split(":")
        run = subprocess.run([sys.executable, __file__, "--one", case], capture_output=True,
                             text=True, check=True)  # fmt: skip
        peak = float(run.stdout.split()[-1])
        cfg = load_config(name)
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, batch_size=int(batch)))
        est = estimate(cfg)
        print(f"{case:<10}{peak / 1e9:>12.2f}{est.total_bytes / 1e9:>12.2f}"
              f"{est.parameters / 1e6:>10.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
