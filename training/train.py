"""Co-training one UVTA policy on human and robot episodes (paper, Section IV-D).

One run per task: human and robot episodes are processed once (uvta.training.cache), split (a
few robot episodes are held out to measure action error), normalised with per-embodiment
statistics fitted on the training split, and sampled with equal mass per embodiment. AdamW
with warm-up and cosine decay, EMA weights for evaluation and export, checkpoints every N
epochs with an exact resume. Under `torchrun` it runs DDP: statistics are computed once on
rank 0 and broadcast, EMA, evaluation and checkpoints live on rank 0.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from uvta.training.cache import CachedEpisode, EpisodeCache
from uvta.training.config import RunConfig, TrainConfig
from uvta.training.dataset import (
    DatasetError,
    EpisodeSet,
    UVTADataset,
    collate_batch,
    fit_normalizer,
    load_episodes,
)
from uvta.training.ema import EMA
from uvta.training.evaluate import ActionError, heldout_action_error
from uvta.training.frames import FrameConfig
from uvta.training.model import UVTAPolicy
from uvta.training.normalizer import Normalizer
from uvta.training.run_state import RunState, resume_run, save_run
from uvta.training.sampler import BalancedSampler
from uvta.training.streams import HUMAN, ROBOT
from uvta.workers import loader_worker

#: Table 1's ablations: model switches, or which embodiments train.
ABLATIONS: dict[str, dict[str, bool]] = {
    "full": {},
    "human_only": {},
    "robot_only": {},
    "no_tactile_prediction": {"use_tactile_head": False},
    "vision_only": {"use_tactile_input": False, "use_tactile_head": False},
    "with_proprio": {"use_proprio": True},
}


@dataclass
class TrainOptions:
    """One training run."""

    archives: list[Path]
    task: str
    out: Path
    config: RunConfig
    ablation: str = "full"
    human_episodes: int | None = None  # use only the first N human episodes (scaling study)
    holdout: int | None = None  # robot episodes held out for evaluation (None: 10%, >= 1)
    split_seed: int | None = None  # which episodes are held out (default: the config's seed)
    resume: bool = False
    cache_dir: Path | None = None
    strict: bool = False
    workers: int = 2  # processes turning new archives into cached frames
    device: str | None = None  # default: cuda when available
    log_every: int = 20  # steps between progress lines
    eval_frames: int = 256  # held-out frames scored at each checkpoint
    say: Callable[[str], None] = field(default=lambda m: print(m, file=sys.stderr, flush=True))


@dataclass
class TrainResult:
    """What a finished run reports."""

    epochs: int
    steps: int
    last_loss: dict[str, float]
    heldout: ActionError | None
    policy_dir: Path | None
    history: list[dict[str, Any]]


@dataclass
class _Data:
    train: UVTADataset
    heldout: UVTADataset | None
    normalizer: Normalizer
    manifest: dict[str, Any]


def model_config_for(config: RunConfig, ablation: str) -> RunConfig:
    """The run's config with the ablation's model switches applied."""
    if ablation not in ABLATIONS:
        raise DatasetError(f"--ablation {ablation!r}: choose one of {', '.join(ABLATIONS)}")
    model = dataclasses.replace(config.model, **ABLATIONS[ablation])
    return dataclasses.replace(config, model=model)


def _digest(ep: CachedEpisode) -> str:
    return ep.directory.name.split("-")[0]


def split_episodes(
    found: EpisodeSet, options: TrainOptions, seed: int
) -> tuple[list[CachedEpisode], list[CachedEpisode], list[CachedEpisode]]:
    """(train human, train robot, held-out robot), chosen reproducibly from content hashes."""
    rng = np.random.default_rng(seed)

    def shuffled(eps: list[CachedEpisode]) -> list[CachedEpisode]:
        eps = sorted(eps, key=_digest)
        return [eps[i] for i in rng.permutation(len(eps))]

    human, robot = shuffled(found.by_embodiment(HUMAN)), shuffled(found.by_embodiment(ROBOT))
    default = max(1, len(robot) // 10) if len(robot) >= 2 else 0  # keep one to train on
    n_hold = options.holdout if options.holdout is not None else default
    if robot and n_hold >= len(robot):
        raise DatasetError(
            f"{len(robot)} robot episode(s) and --holdout {n_hold}: keep some for training"
        )
    heldout, robot = robot[:n_hold], robot[n_hold:]
    if options.human_episodes is not None:
        if options.human_episodes > len(human):
            raise DatasetError(
                f"--human-episodes {options.human_episodes}: only {len(human)} human episodes"
            )
        human = human[: options.human_episodes]
    return human, robot, heldout


def _manifest(groups: dict[str, list[CachedEpisode]], options: TrainOptions) -> dict[str, Any]:
    rows = [
        {
            "split": split,
            "source": ep.meta["source"],
            "digest": _digest(ep),
            "embodiment": ep.embodiment,
            "frames": ep.frames,
            "episode_id": ep.meta["episode_id"],
        }
        for split, eps in groups.items()
        for ep in eps
    ]
    return {
        "task": options.task,
        "ablation": options.ablation,
        "human_episodes": options.human_episodes,
        "episodes": rows,
    }


def prepare_data(options: TrainOptions, config: RunConfig, rank: int = 0) -> _Data:
    """Process, split and normalise the archives (statistics from rank 0 under DDP)."""
    cache = EpisodeCache(
        options.cache_dir,
        FrameConfig(horizon=config.model.horizon),
        image_size=config.model.image_size,
    )
    ddp = dist.is_available() and dist.is_initialized()
    quiet = (lambda _m: None) if rank else options.say
    if ddp and rank:
        dist.barrier()  # rank 0 processes new archives first
    found = load_episodes(
        options.archives, cache, options.task, options.strict, options.workers, quiet
    )
    if ddp and not rank:
        dist.barrier()
    if not found.episodes:
        raise DatasetError(
            f"no usable {options.task} episodes under {', '.join(map(str, options.archives))}"
        )
    seed = config.train.seed if options.split_seed is None else options.split_seed
    human, robot, heldout = split_episodes(found, options, seed)
    stats = [fit_normalizer(human + robot).to_dict() if not rank else None]
    if ddp:
        dist.broadcast_object_list(stats, src=0)
    normalizer = Normalizer.from_dict(stats[0])
    train_eps = {"human_only": human, "robot_only": robot}.get(options.ablation, human + robot)
    if not train_eps:
        raise DatasetError(f"ablation {options.ablation}: no episodes left to train on")
    if heldout and ROBOT not in normalizer.stats:
        raise DatasetError("no robot training episodes: the policy could not decode actions")
    used = {id(e) for e in train_eps}
    unused = [e for e in human + robot if id(e) not in used]
    manifest = _manifest({"train": train_eps, "heldout": heldout, "unused": unused}, options)

    def samples(eps: list[CachedEpisode]) -> UVTADataset:
        return UVTADataset.for_model(eps, normalizer, config.model)

    eval_ds = samples(heldout) if heldout else None
    return _Data(samples(train_eps), eval_ds, normalizer, manifest)


def _lr_lambda(warmup: int, total: int) -> Callable[[int], float]:
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))

    return f


def _distributed() -> tuple[int, int, int]:
    """(rank, world size, local rank); starts the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, 0
    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), world, int(os.environ.get("LOCAL_RANK", "0"))


@dataclass
class _Run:
    """Everything one training run steps: model, EMA, optimiser, schedule, data order, noise."""

    config: RunConfig
    device: torch.device
    rank: int
    world: int
    data: _Data
    model: UVTAPolicy
    net: torch.nn.Module  # the model, or its DDP wrapper
    ema: EMA
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    sampler: BalancedSampler
    loader: DataLoader
    noise_gen: torch.Generator
    state: RunState
    total_steps: int
    epochs: int  # the epochs that cover total_steps
    epoch: int = 0
    step: int = 0


def train(options: TrainOptions) -> TrainResult:
    """Run (or resume) one co-training run; returns its last losses and held-out error."""
    rank, world, local_rank = _distributed()
    config = model_config_for(options.config, options.ablation)
    device = _pick_device(options, local_rank)
    torch.manual_seed(config.train.seed)
    data = prepare_data(options, config, rank)
    say = options.say if rank == 0 else (lambda _m: None)
    _describe(data, config, options, say)
    run = _build(config, data, device, rank, world)
    if options.resume:
        run.epoch, run.step, path = resume_run(options.out, data.manifest, run.state)
        say(f"resumed from {path} (epoch {run.epoch}, step {run.step})")
    if rank == 0:
        _write_dataset(options.out, data)
    last: dict[str, float] = {}
    heldout: ActionError | None = None
    policy_dir: Path | None = None
    history: list[dict[str, Any]] = []
    clock = (time.monotonic(), run.step)
    epochs = run.epochs
    for epoch in range(run.epoch, epochs):
        last = _train_epoch(run, epoch, options, say, clock)
        done = epoch + 1
        if done % config.train.checkpoint_every == 0 or done == epochs:
            if rank == 0:
                heldout, policy_dir = _checkpoint(run, options, done, last, history, say)
            if world > 1:
                dist.barrier()
    if world > 1:
        dist.destroy_process_group()
    return TrainResult(epochs, run.step, last, heldout, policy_dir, history)


def _pick_device(options: TrainOptions, local_rank: int) -> torch.device:
    """The asked-for device, else this rank's GPU, else the CPU."""
    if options.device:
        device = torch.device(options.device)
    elif torch.cuda.is_available():
        device = torch.device("cuda", local_rank)
    else:
        device = torch.device("cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    return device


def make_optimizer(
    model: torch.nn.Module, tc: TrainConfig, device: torch.device
) -> torch.optim.AdamW:
    """The run's AdamW. Its fused kernel updates every tensor in one pass: on a CPU a quarter
    of the per-tensor loop's time (13 against 55 ms for the CPU recipe's weights)."""
    return torch.optim.AdamW(model.parameters(), lr=tc.lr, betas=tuple(tc.adam_betas),  # type: ignore[arg-type]
                             eps=tc.adam_eps, weight_decay=tc.weight_decay,
                             fused=device.type in ("cpu", "cuda"))  # fmt: skip


def _build(config: RunConfig, data: _Data, device: torch.device, rank: int, world: int) -> _Run:
    """Model, EMA, AdamW, the balanced sampler and loader, the warm-up + cosine schedule."""
    tc = config.train
    model = UVTAPolicy(config.model).to(device)
    ema = EMA(model, tc.ema_power, tc.ema_inv_gamma, tc.ema_min_decay, tc.ema_max_decay,
              tc.ema_update_after_step)  # fmt: skip
    optimizer = make_optimizer(model, tc, device)
    sampler = BalancedSampler(data.train.embodiment_of, seed=tc.seed, rank=rank, world_size=world)
    workers = min(tc.num_workers, os.cpu_count() or 1)  # more than cores only slows loading
    loader = DataLoader(
        data.train,
        batch_size=max(1, tc.batch_size // world),
        sampler=sampler,
        collate_fn=collate_batch,
        num_workers=workers,
        persistent_workers=workers > 0,
        worker_init_fn=loader_worker,  # Ctrl-C is the parent's; a worker dies with it
        pin_memory=device.type == "cuda",
    )
    total_steps = tc.steps or tc.epochs * len(loader)
    epochs = math.ceil(total_steps / len(loader))
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, _lr_lambda(min(tc.lr_warmup_steps, max(1, total_steps // 10)), total_steps)
    )
    noise_gen = torch.Generator(device=device).manual_seed(tc.seed * 1000 + rank)
    state = RunState(model, ema, optimizer, scheduler, noise_gen)
    net: torch.nn.Module = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )
    return _Run(config, device, rank, world, data, model, net, ema, optimizer, scheduler,
                sampler, loader, noise_gen, state, total_steps, epochs)  # fmt: skip


def _write_dataset(out: Path, data: _Data) -> None:
    """RUN/dataset/: the normalisation statistics and the episode manifest of this run."""
    (out / "dataset").mkdir(parents=True, exist_ok=True)
    (out / "dataset" / "normalizer.json").write_text(json.dumps(data.normalizer.to_dict()))
    (out / "dataset" / "manifest.json").write_text(json.dumps(data.manifest, indent=1))


def _train_epoch(
    run: _Run, epoch: int, options: TrainOptions, say: Callable, clock: tuple[float, int]
) -> dict[str, float]:
    """One pass over the loader; returns the last step's loss parts."""
    tc = run.config.train
    autocast = (
        torch.autocast(run.device.type, dtype=torch.bfloat16)
        if tc.use_bf16(run.device.type)
        else nullcontext()
    )
    run.sampler.set_epoch(epoch)
    run.model.train()
    last: dict[str, float] = {}
    for batch in run.loader:
        if run.step >= run.total_steps:  # a step budget ends inside its last epoch
            break
        batch = {k: v.to(run.device, non_blocking=True) for k, v in batch.items()}
        with autocast:
            parts = run.net(batch, generator=run.noise_gen)
        parts["loss"].backward()
        run.optimizer.step()
        run.scheduler.step()
        run.optimizer.zero_grad(set_to_none=True)
        run.ema.update(run.model)
        run.step += 1
        last = {k: float(v.detach()) for k, v in parts.items()}
        if run.rank == 0 and (run.step % options.log_every == 0 or run.step == run.total_steps):
            _progress(run, epoch, last, options, say, clock)
    return last


def _progress(
    run: _Run, epoch: int, last: dict[str, float], options: TrainOptions, say: Callable,
    clock: tuple[float, int],
) -> None:  # fmt: skip
    tc, (t_start, steps_at_start) = run.config.train, clock
    rate = (run.step - steps_at_start) * tc.batch_size / (time.monotonic() - t_start)
    eta = (run.total_steps - run.step) * tc.batch_size / max(rate, 1e-9)
    say(
        f"epoch {epoch + 1}/{run.epochs} step {run.step}/{run.total_steps} "
        f"loss {last['loss']:.4f} (wrist {last['wrist']:.4f} hand {last['hand']:.4f}"
        f" tactile {last['tactile']:.4f}) {rate:.0f} samples/s "
        f"ETA {_duration(eta)}"
    )
    _log(options.out / "train_log.jsonl",
         {"epoch": epoch + 1, "step": run.step, **last, "samples_per_s": rate})  # fmt: skip


def _checkpoint(
    run: _Run, options: TrainOptions, done: int, last: dict[str, float],
    history: list[dict[str, Any]], say: Callable,
) -> tuple[ActionError | None, Path]:  # fmt: skip
    """Score the EMA policy on the held-out episodes, log it, save checkpoint and policy."""
    heldout = _evaluate(run.ema.model, run.data, options, run.device, done, say)
    row = {"epoch": done, "step": run.step, **last,
           **({"heldout": heldout.as_dict()} if heldout else {})}  # fmt: skip
    history.append(row)
    _log(options.out / "train_log.jsonl", row)
    ckpt, policy_dir = save_run(options.out, run.config, run.data.normalizer, run.data.manifest,
                                run.state, done, run.step)  # fmt: skip
    say(f"saved {ckpt} and the EMA policy {policy_dir}")
    return heldout, policy_dir


def _describe(data: _Data, config: RunConfig, options: TrainOptions, say: Callable) -> None:
    by = {HUMAN: 0, ROBOT: 0}
    for ep in data.train.episodes:
        by[ep.embodiment] += 1
    held = len(data.heldout.episodes) if data.heldout else 0
    counts = config.model
    say(
        f"task {options.task}, ablation {options.ablation}: {by[HUMAN]} human + {by[ROBOT]} "
        f"robot training episodes ({len(data.train)} samples), {held} robot held out; "
        f"image {counts.image_size}, condition {counts.condition_dim}-D"
    )


def _evaluate(
    model: UVTAPolicy,
    data: _Data,
    options: TrainOptions,
    device: torch.device,
    epoch: int,
    say: Callable,
) -> ActionError | None:
    if data.heldout is None:
        return None
    err = heldout_action_error(model, data.heldout, options.eval_frames, device=device)
    say(
        f"epoch {epoch}: held-out robot action error {err.normalised_mse:.4f} (normalised), "
        f"wrist {err.wrist_mm:.1f} mm, joints {err.joints_rad:.3f} rad over {err.frames} frames; "
        f"{err.shuffled_mse:.4f} with the observations shuffled between frames"
    )
    return err


def _log(path: Path, row: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


def _duration(s: float) -> str:
    s = int(max(s, 0))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


__all__ = [
    "ABLATIONS",
    "TrainOptions",
    "TrainResult",
    "model_config_for",
    "prepare_data",
    "split_episodes",
    "train",
]
