"""Load a `uvta-export lerobot` dataset with LeRobot itself and iterate it.

LeRobot pins other torch, rerun and OpenCV versions than uvta, so run this in its own
environment (it imports nothing from uvta):

    python -m venv lerobot-env && lerobot-env/bin/pip install lerobot
    lerobot-env/bin/python tools/bench/lerobot_check.py DATASET [--backend pyav|torchcodec]

It opens the dataset offline, checks the totals against meta/info.json, iterates one
shuffled DataLoader batch, asks for a 16-step action chunk and the previous frame through
`delta_timestamps` at an episode's first frame (padding), with --all decodes every frame
(each video frame is matched to its timestamp within LeRobot's 1e-4 s tolerance), and with
--act-steps N trains a small ACT policy for N steps on CPU, normalised with the dataset's
statistics (state, touch and the wrist image in, 16-step action chunks out).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # a local dataset needs no Hub


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("dataset", type=Path, help="the folder uvta-export wrote")
    p.add_argument("--backend", default="pyav", choices=["pyav", "torchcodec"])
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--all", action="store_true", help="decode every frame")
    p.add_argument("--act-steps", type=int, default=0, metavar="N", help="ACT training steps")
    args = p.parse_args()
    import lerobot
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info = json.loads((args.dataset / "meta" / "info.json").read_text())
    t0 = time.monotonic()
    ds = LeRobotDataset("local/uvta", root=args.dataset, video_backend=args.backend)
    print(f"lerobot {getattr(lerobot, '__version__', '?')}, torch {torch.__version__}, "
          f"backend {args.backend}; opened in {time.monotonic() - t0:.1f} s")  # fmt: skip
    print(f"frames {len(ds)}, episodes {ds.num_episodes}, fps {ds.fps}, "
          f"tasks {list(ds.meta.tasks.index)}")  # fmt: skip
    assert len(ds) == info["total_frames"] and ds.num_episodes == info["total_episodes"]
    print("stats:", sorted(ds.meta.stats) if ds.meta.stats else None)
    loader = torch.utils.data.DataLoader(ds, batch_size=args.batch_size, shuffle=True)
    batch = next(iter(loader))
    for key, value in batch.items():
        shown = tuple(value.shape) if torch.is_tensor(value) else f"{len(value)} x {value[0]!r}"
        print(f"  batch[{key!r}]: {shown}" + (f" {value.dtype}" if torch.is_tensor(value) else ""))
    key = "observation.images.wrist"
    img = batch[key]
    assert img.dtype == torch.float32 and float(img.min()) >= 0.0 and float(img.max()) <= 1.0
    assert tuple(img.shape[1:]) == (3, *info["features"][key]["shape"][:2])
    fps = ds.fps
    chunked = LeRobotDataset("local/uvta", root=args.dataset, video_backend=args.backend,
                             delta_timestamps={key: [-1 / fps, 0.0],
                                               "action": [k / fps for k in range(16)]})  # fmt: skip
    first = int(ds.meta.episodes[0]["dataset_from_index"])
    item = chunked[first]
    print(f"delta_timestamps at frame {first}: {key} {tuple(item[key].shape)} pad "
          f"{item[key + '_is_pad'].tolist()}, action {tuple(item['action'].shape)}, "
          f"action pad at the end {item['action_is_pad'][-3:].tolist()}")  # fmt: skip
    assert item[key + "_is_pad"].tolist() == [True, False]
    if args.all:
        t0 = time.monotonic()
        for i in range(len(ds)):
            it = ds[i]
            assert int(it["index"]) == i and it[key].shape == img.shape[1:]
        print(f"decoded all {len(ds)} frames in {time.monotonic() - t0:.1f} s")
    if args.act_steps:
        _train_act(args, ds.fps)
    print("OK")
    return 0


def _train_act(args: argparse.Namespace, fps: int) -> None:
    """A few optimiser steps of a small ACT on the dataset (proves the stats and chunks)."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cfg = ACTConfig(device="cpu", chunk_size=16, n_action_steps=16, dim_model=64, n_heads=2,
                    dim_feedforward=128, n_encoder_layers=1, n_decoder_layers=1,
                    pretrained_backbone_weights=None, use_vae=False)  # fmt: skip
    ds = LeRobotDataset("local/uvta", root=args.dataset, video_backend=args.backend,
                        delta_timestamps={"action": [k / fps for k in range(16)]})  # fmt: skip
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    print("ACT inputs:", {k: tuple(v.shape) for k, v in cfg.input_features.items()})
    opt = torch.optim.AdamW(policy.parameters(), 1e-4)
    loader = torch.utils.data.DataLoader(ds, batch_size=args.batch_size, shuffle=True)
    for step, batch in zip(range(args.act_steps), loader, strict=False):
        loss, _ = policy.forward(pre(batch))
        loss.backward()
        opt.step()
        opt.zero_grad()
        print(f"  ACT step {step}: loss {loss.item():.4f}")
        assert torch.isfinite(loss)


if __name__ == "__main__":
    sys.exit(main())
