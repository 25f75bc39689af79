"""`uvta-train`: co-train a UVTA policy on archives, or inspect what the archives hold."""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

import numpy as np
import torch

from uvta.ctrl_c import stop_within
from uvta.outputs import holds_episodes
from uvta.training.cache import EpisodeCache, default_cache_dir
from uvta.training.checkpoint import CheckpointError
from uvta.training.config import ConfigError, load_config
from uvta.training.dataset import DatasetError, EpisodeSet, fit_normalizer, load_episodes
from uvta.training.device import check_device
from uvta.training.frames import FrameConfig
from uvta.training.memory import check_fits
from uvta.training.streams import HUMAN, ROBOT
from uvta.training.train import ABLATIONS, TrainOptions, train


def build_parser() -> argparse.ArgumentParser:
    """The command line of uvta-train."""
    p = argparse.ArgumentParser(
        prog="uvta-train",
        description="Co-train one UVTA policy per task on human and robot MCAP episodes "
        "(equal sampling mass per embodiment, EMA weights, checkpoints with exact resume). "
        "Under `torchrun --nproc-per-node N` it trains with DDP.",
        epilog="Episodes are processed once into a cache (--cache); a changed archive is "
        "processed again. Unusable archives are skipped with a warning naming the file "
        "(--strict makes that an error).",
    )
    p.add_argument(
        "--archives",
        nargs="+",
        type=Path,
        required=True,
        metavar="DIR",
        help="archive folders (or .mcap files) with human and robot episodes",
    )
    p.add_argument("--task", help="required to train: this task's episodes, e.g. liquid_transfer")
    p.add_argument(
        "--out",
        type=Path,
        metavar="RUN",
        help="required to train: a new run folder (checkpoints, policy, logs); an existing "
        "run only with --resume",
    )
    p.add_argument(
        "--config",
        default="full",
        help="'full' (the paper's model, for a GPU), 'cpu' (the CPU recipe: a small ResNet, "
        "about 30 min on 2 cores), 'tiny' (smoke runs) or a TOML file (full)",
    )
    p.add_argument("--epochs", type=int, help="override the config's epoch count (the config's)")
    p.add_argument(
        "--steps",
        type=int,
        help="train this many optimiser steps instead of epochs (the config's budget; cpu: 3000)",
    )
    p.add_argument("--lr", type=float, help="override the config's peak learning rate")
    p.add_argument("--batch-size", type=int, help="override the config's batch size (the config's)")
    p.add_argument(
        "--resume", action="store_true", help="continue the run in --out from its last checkpoint"
    )
    p.add_argument(
        "--ablation",
        choices=list(ABLATIONS),
        default="full",
        help="Table 1 variant: full, human_only, no_tactile_prediction, vision_only, "
        "with_proprio; robot_only (no human episodes) is the 0-human point of the "
        "scaling study, not a Table 1 row (full)",
    )
    p.add_argument(
        "--human-episodes",
        type=int,
        metavar="N",
        help="use only N human episodes (the scaling study: 0, 250, 500, ...; default all)",
    )
    p.add_argument(
        "--holdout",
        type=int,
        metavar="N",
        help="robot episodes held out to measure action error (default 10%%, >= 1)",
    )
    p.add_argument("--seed", type=int, help="override the config's seed (the config's)")
    p.add_argument("--device", help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--cache", type=Path, help=f"processed-episode cache ({default_cache_dir()})")
    p.add_argument("--workers", type=int, default=2, help="processes for new archives (2)")
    p.add_argument(
        "--inspect",
        action="store_true",
        help="print the dataset (episodes, frames, ranges, rejects) and exit",
    )
    p.add_argument("--strict", action="store_true", help="an unusable archive is an error")
    return p


def _ranges(low: np.ndarray, high: np.ndarray) -> str:
    return f"[{low.min():.4g}, {high.max():.4g}]"


def inspect(found: EpisodeSet, out: TextIO | None = None) -> None:
    """Print episodes per embodiment, frames, normalisation ranges and rejected archives."""
    w = (out or sys.stdout).write
    w(f"{'embodiment':<12}{'episodes':>9}{'frames':>9}{'seconds':>9}\n")
    for emb in (HUMAN, ROBOT):
        eps = found.by_embodiment(emb)
        frames = sum(e.frames for e in eps)
        w(f"{emb:<12}{len(eps):>9}{frames:>9}{frames / 30.0:>9.1f}\n")
    if found.episodes:
        norm = fit_normalizer(found.episodes)
        w("\nnormalisation ranges (min-max per embodiment, mapped to [-1, 1]):\n")
        for emb in norm.embodiments:
            st = norm.stats[emb]
            a = st["action"]
            w(
                f"  {emb}: wrist translation (m) {_ranges(a.low[:3], a.high[:3])}, "
                f"joints (rad) {_ranges(a.low[9:], a.high[9:])}, "
                f"touch {_ranges(st['tactile'].low, st['tactile'].high)} "
                f"({'FSR counts' if emb == HUMAN else 'VTPM deformation'}, baseline-corrected)\n"
            )
    notes = [(e.meta["source"], n) for e in found.episodes for n in e.meta.get("notes", [])]
    if notes:
        w("\ntrimmed:\n")
        for src, n in notes:
            w(f"  {src}: {n}\n")
    if found.other_task:
        w(f"\n{found.other_task} episode(s) of other tasks not used\n")
    w(f"\nrejected: {len(found.rejected)}\n")
    for r in found.rejected:
        w(f"  {r.reason}\n")


def _check_args(args: argparse.Namespace) -> None:
    """One line for a number or device that cannot be meant; a note for an empty config."""
    for flag, value, least in (
        ("--holdout", args.holdout, 1),
        ("--human-episodes", args.human_episodes, 0),
        ("--epochs", args.epochs, 1),
        ("--steps", args.steps, 1),
        ("--batch-size", args.batch_size, 1),
        ("--workers", args.workers, 1),
    ):
        if value is not None and value < least:
            raise ValueError(f"{flag} {value}: must be at least {least}")
    check_device(args.device)
    path = Path(args.config)
    if path.suffix == ".toml" and path.is_file() and not path.read_text().strip():
        where = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
        print(
            f"uvta-train: note: config {path} is empty: training the full paper model (every "
            f"default) on {where}; --config tiny is the CPU smoke run",
            file=sys.stderr,
        )


def _check_out(out: Path, resume: bool, archives: list[Path]) -> None:
    """A new run folder, or an existing run with --resume; never a file or an archive."""
    what = f"--out {out}"
    if out.exists() and not out.is_dir():
        raise ValueError(f"{what}: is a file; name a run folder (a new one, or a run + --resume)")
    resolved = out.resolve()
    for a in (a.resolve() for a in archives):
        if a == resolved or a in resolved.parents or resolved in a.parents:
            raise ValueError(f"{what}: is inside --archives or holds them; name a run folder")
    held = out.is_dir() and any(out.iterdir())
    if held and holds_episodes(out):
        raise ValueError(f"{what}: holds MCAP episodes; name a run folder of its own")
    if held and not resume:
        raise ValueError(
            f"{what}: already holds a run; pass --resume to continue it, or name a new folder"
        )
    existing = next(p for p in (out.absolute(), *out.absolute().parents) if p.exists())
    if not os.access(existing, os.W_OK | os.X_OK):  # checked, not created: nothing is left
        raise ValueError(f"{what}: cannot write in {existing}; choose a writable folder")


def _device(name: str | None) -> torch.device:
    if name:
        return torch.device(name)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def main(argv: list[str] | None = None) -> int:
    """Entry point of uvta-train."""
    args = build_parser().parse_args(argv)
    with stop_within(STOP_S, lambda: _stopped_line(args.out)) as said:
        return _main(args, said.once)


STOP_S = 0.5  # Ctrl-C ends the run within this (plus the exit), even inside a long step


def _stopped_line(out: Path | None) -> str:
    kept = sorted(out.glob("checkpoints/epoch_*")) if out and out.is_dir() else []
    resume = " (--resume continues)" if kept else ""
    return f"uvta-train: stopped (Ctrl-C); {len(kept)} finished checkpoint(s) kept in {out}{resume}"


def _main(args: argparse.Namespace, say_stopped: Callable[[str], None]) -> int:
    try:
        _check_args(args)
        config = load_config(args.config)
        if args.lr is not None and not (math.isfinite(args.lr) and 0 < args.lr < 1):
            raise ValueError(f"--lr {args.lr}: must be a learning rate between 0 and 1")
        # --epochs asks for an epoch count, so it sets aside a config's step budget
        steps = 0 if args.epochs is not None and args.steps is None else args.steps
        config = config.with_train(epochs=args.epochs, steps=steps, lr=args.lr,
                                   batch_size=args.batch_size, seed=args.seed)  # fmt: skip
        if args.inspect:
            cache = EpisodeCache(
                args.cache, FrameConfig(horizon=config.model.horizon), config.model.image_size
            )
            found = load_episodes(args.archives, cache, args.task, args.strict, args.workers)
            inspect(found)
            return 0
        if args.task is None or args.out is None:
            raise DatasetError("training needs --task and --out (or use --inspect)")
        if int(os.environ.get("RANK", "0")) == 0:  # under torchrun rank 0 checks for all
            _check_out(args.out, args.resume, args.archives)
        if int(os.environ.get("WORLD_SIZE", "1")) == 1:
            check_fits(config, _device(args.device), args.config)
        result = train(
            TrainOptions(
                archives=args.archives,
                task=args.task,
                out=args.out,
                config=config,
                ablation=args.ablation,
                human_episodes=args.human_episodes,
                holdout=args.holdout,
                resume=args.resume,
                cache_dir=args.cache,
                strict=args.strict,
                workers=args.workers,
                device=args.device,
            )
        )
    except (ConfigError, DatasetError, CheckpointError, ValueError, MemoryError) as e:
        print(f"uvta-train: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        say_stopped(_stopped_line(args.out))
        return 130
    if int(os.environ.get("RANK", "0")) != 0:
        return 0  # under torchrun only rank 0 reports
    held = result.heldout
    print(
        f"trained {result.epochs} epochs ({result.steps} steps); final loss "
        f"{result.last_loss.get('loss', float('nan')):.4f}; policy in {result.policy_dir}"
        + (f"; held-out action error {held.normalised_mse:.4f}" if held else "")
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
