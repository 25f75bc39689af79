"""Training and inference benchmark of the UVTA policy on this machine.

    python tools/bench/train.py [--configs tiny,full] [--steps 10] [--batch N] [--workers N]

For each config: training samples/s over `--steps` optimisation steps after `--warmup` ones
(AdamW + EMA update, bf16 autocast on CUDA as training does), inference ms per action chunk
(16 DDIM steps, batch 1), and the data loader's share of step time: the time spent waiting
for the next batch from the DataLoader over the whole step. Batches are real ones: a few
simulated robot episodes (uvta.sim.robot_episodes) are written to a temporary folder, processed by
uvta.training.cache.EpisodeCache at the config's image size and served by UVTADataset through the
co-training sampler, as `uvta-train` reads them.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from uvta.sim.robot_episodes import RobotSimOptions, session_metadata, write_robot_episode
from uvta.training.cache import EpisodeCache
from uvta.training.config import RunConfig, load_config
from uvta.training.dataset import UVTADataset, collate_batch, fit_normalizer, load_episodes
from uvta.training.ema import EMA
from uvta.training.model import UVTAPolicy
from uvta.training.sampler import BalancedSampler
from uvta.training.train import make_optimizer


@dataclass
class Result:
    """One config's numbers."""

    config: str
    batch: int
    workers: int
    bf16: bool
    params_m: float
    samples_per_s: float
    step_ms: float
    wait_ms: float
    loader_share: float
    infer_ms: float
    ddim_steps: int


def write_archives(folder: Path, count: int, seconds: float) -> Path:
    """`count` simulated robot episodes of `seconds` each under folder/archives."""
    out = folder / "archives"
    for i in range(count):
        options = RobotSimOptions(seed=i, duration_s=seconds)
        meta = session_metadata(options, "liquid_transfer", f"bench{i}", "bench",
                                "2025-01-01T00:00:00")  # fmt: skip
        write_robot_episode(out / f"bench{i}.mcap", options, meta)
    return out


def make_loader(
    archives: Path, cache_root: Path, cfg: RunConfig, batch: int, workers: int, draws: int
) -> tuple[UVTADataset, DataLoader]:
    """Dataset over the processed archives and a DataLoader drawing `draws` samples."""
    cache = EpisodeCache(cache_root, image_size=cfg.model.image_size)
    episodes = load_episodes([archives], cache, progress=lambda _: None).episodes
    data = UVTADataset(episodes, fit_normalizer(episodes))
    sampler = BalancedSampler(data.embodiment_of, num_samples=draws, seed=cfg.train.seed)
    loader = DataLoader(data, batch_size=batch, sampler=sampler, collate_fn=collate_batch,
                        num_workers=workers, pin_memory=torch.cuda.is_available(),
                        drop_last=True)  # fmt: skip
    return data, loader


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_training(
    model: UVTAPolicy, cfg: RunConfig, loader: DataLoader, device: torch.device, warmup: int,
    steps: int, bf16: bool,
) -> tuple[float, float, float]:  # fmt: skip
    """(seconds per step, seconds waiting for the loader per step, samples per step)."""
    t = cfg.train
    opt = make_optimizer(model, t, device)
    ema = EMA(model, t.ema_power, t.ema_inv_gamma, t.ema_min_decay, t.ema_max_decay)
    model.train()
    batches = iter(loader)
    total = wait = 0.0
    samples = 0
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        batch = next(batches)
        t1 = time.perf_counter()
        batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            loss = model(batch)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        ema.update(model)
        _sync(device)
        t2 = time.perf_counter()
        if i >= warmup:
            total, wait = total + (t2 - t0), wait + (t1 - t0)
            samples += len(batch["embodiment"])
    return total / steps, wait / steps, samples / steps


@torch.no_grad()
def bench_inference(
    model: UVTAPolicy, data: UVTADataset, device: torch.device, reps: int, bf16: bool
) -> float:
    """Milliseconds per action chunk (DDIM, batch 1) after one warm-up chunk."""
    model.eval()
    sample = data.__getitems__([0])
    image, tactile = sample["image"].to(device), sample["tactile"].to(device)
    proprio = sample["proprio"].to(device) if model.cfg.use_proprio else None
    g = torch.Generator(device=device).manual_seed(0)
    times = []
    for i in range(reps + 1):
        t0 = time.perf_counter()
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            model.sample(image, tactile, proprio, generator=g)
        _sync(device)
        if i:
            times.append(time.perf_counter() - t0)
    return 1e3 * sum(times) / len(times)


def run_config(name: str, args: argparse.Namespace, archives: Path, cache: Path) -> Result:
    """Benchmark one config."""
    cfg = load_config(name)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    bf16 = cfg.train.use_bf16(device.type)
    batch = args.batch or cfg.train.batch_size
    workers = cfg.train.num_workers if args.workers is None else args.workers
    draws = batch * (args.warmup + args.steps)
    data, loader = make_loader(archives, cache, cfg, batch, workers, draws)
    torch.manual_seed(cfg.train.seed)
    model = UVTAPolicy(cfg.model).to(device)
    params = model.parameter_counts()["total"] / 1e6
    step, wait, per_step = bench_training(model, cfg, loader, device, args.warmup, args.steps,
                                          bf16)  # fmt: skip
    infer = bench_inference(model, data, device, args.infer_reps, bf16)
    return Result(name, batch, workers, bf16, params, per_step / step, 1e3 * step, 1e3 * wait,
                  wait / step, infer, cfg.model.inference_steps)  # fmt: skip


HEADER = (
    f"{'config':<8}{'batch':>6}{'workers':>8}{'bf16':>6}{'params M':>10}{'samples/s':>11}"
    f"{'step ms':>10}{'loader ms':>11}{'loader %':>10}{'infer ms/chunk':>16}{'DDIM':>6}"
)


def line(r: Result) -> str:
    """One table row."""
    return (f"{r.config:<8}{r.batch:>6}{r.workers:>8}{'yes' if r.bf16 else 'no':>6}"
            f"{r.params_m:>10.1f}{r.samples_per_s:>11.1f}{r.step_ms:>10.0f}{r.wait_ms:>11.1f}"
            f"{100 * r.loader_share:>9.1f}%{r.infer_ms:>16.1f}{r.ddim_steps:>6}")  # fmt: skip


def describe_device() -> str:
    """The compute device in words."""
    if torch.cuda.is_available():
        return f"CUDA {torch.cuda.get_device_name(0)}"
    return f"CPU ({torch.get_num_threads()} torch threads)"


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", default="tiny,full", help="comma-separated config names/files")
    ap.add_argument("--steps", type=int, default=10, help="timed optimisation steps")
    ap.add_argument("--warmup", type=int, default=2, help="untimed steps first")
    ap.add_argument("--batch", type=int, default=None, help="batch size (default: config's)")
    ap.add_argument("--workers", type=int, default=None, help="DataLoader workers (config's)")
    ap.add_argument("--infer-reps", type=int, default=5, help="timed chunks per config")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (torch's)")
    ap.add_argument("--episodes", type=int, default=3, help="simulated robot episodes")
    ap.add_argument("--seconds", type=float, default=4.0, help="length of each episode")
    args = ap.parse_args(argv)
    if args.steps < 1 or args.warmup < 0 or args.infer_reps < 1 or args.episodes < 1:
        ap.error("--steps, --infer-reps and --episodes must be >= 1, --warmup >= 0")
    if args.threads:
        torch.set_num_threads(args.threads)
    names = [n.strip() for n in args.configs.split(",") if n.strip()]
    with tempfile.TemporaryDirectory(prefix="uvta-bench-") as tmp:
        t0 = time.perf_counter()
        archives = write_archives(Path(tmp), args.episodes, args.seconds)
        took = time.perf_counter() - t0
        print(f"{args.episodes} simulated robot episodes of {args.seconds:g} s written in "
              f"{took:.1f} s; device: {describe_device()}", flush=True)  # fmt: skip
        results = []
        for name in names:
            t0 = time.perf_counter()
            results.append(run_config(name, args, archives, Path(tmp) / "cache"))
            print(f"  {name}: done in {time.perf_counter() - t0:.0f} s", flush=True)
    print(
        f"\n{args.steps} timed steps after {args.warmup} warm-up; inference: one 16-step chunk, "
        f"batch 1, mean of {args.infer_reps}; loader %: DataLoader wait / step time"
    )
    print(HEADER)
    for r in results:
        print(line(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
