"""How much memory a training config needs, told before the run starts.

The estimate is the weights' share (weights, gradients, AdamW's two moments, the EMA copy:
5 x 4 bytes per parameter, counted on the meta device so nothing is allocated) plus the
activations one step keeps for its backward pass: per sample, per ViT block,
ACT_FLOATS_PER_TOKEN floats per token (timm's fused attention keeps no tokens^2 scores), times
the batch. ACT_FLOATS_PER_TOKEN and the fixed overhead are fitted to the peak resident memory
of real training steps on a CPU (tools/bench/train_memory.py prints the comparison: the full
model measured 2.88, 3.23, 3.79, 4.85 GB at batch 1, 2, 4, 8, i.e. 2.6 GB + 0.28 GB a sample;
the tiny one 0.8 GB). Under bf16 autocast (CUDA) the saved activations are taken as 0.6 of
that, not measured here.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from uvta.training.config import ModelConfig, RunConfig

ACT_FLOATS_PER_TOKEN = 20  # saved tensors per token and block (LN, qkv, MLP, GELU, residuals)
OVERHEAD_BYTES = 750e6  # the interpreter, torch, the loader and the cached episodes
BF16_ACTIVATIONS = 0.6  # share of the fp32 activations kept under bf16 autocast
HEADROOM = 0.85  # use at most this share of what the machine has free


@dataclass(frozen=True)
class MemoryEstimate:
    """Bytes one training process needs, and where they go."""

    parameters: int
    weights_bytes: float
    activation_bytes: float

    @property
    def total_bytes(self) -> float:
        """Everything, the fixed overhead included."""
        return self.weights_bytes + self.activation_bytes + OVERHEAD_BYTES


def parameter_count(cfg: ModelConfig) -> int:
    """Parameters of the UVTA model for `cfg`, built on the meta device (no memory)."""
    from uvta.training.model import UVTAPolicy

    with torch.device("meta"):
        model = UVTAPolicy(cfg)
    return sum(p.numel() for p in model.parameters())


def estimate(
    config: RunConfig, batch_size: int | None = None, bf16: bool = False
) -> MemoryEstimate:
    """The memory one step of `config` needs at its (or the given) batch size."""
    m = config.model
    batch = batch_size or config.train.batch_size
    params = parameter_count(m)
    # The ViT's formula serves the ResNet encoder too, on the side of caution: the cpu
    # config is estimated at 1.58 GB and peaked at 1.21 GB resident in a real run.
    tokens = (m.image_size // m.patch_size) ** 2 + 1
    per_block = ACT_FLOATS_PER_TOKEN * tokens * m.vit_embed_dim
    per_sample = per_block * m.vit_depth + 3 * m.image_size**2  # plus the float image
    share = BF16_ACTIVATIONS if bf16 else 1.0
    return MemoryEstimate(params, 5 * 4 * params, 4.0 * per_sample * batch * share)


def available_bytes(device: torch.device) -> float:
    """Free memory for a run on `device`: the GPU's free memory, else MemAvailable."""
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        return float(free)
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"))


def check_fits(config: RunConfig, device: torch.device, config_name: str) -> MemoryEstimate:
    """Refuse (one-line MemoryError) a config the device cannot hold; returns the estimate."""
    est = estimate(config, bf16=config.train.use_bf16(device.type))
    free = available_bytes(device)
    if est.total_bytes > HEADROOM * free:
        where = "this GPU" if device.type == "cuda" else "this machine"
        hint = (
            "a smaller --batch-size or --config tiny"
            if device.type == "cuda"
            else "--config cpu (or tiny), a smaller --batch-size, or a GPU (--device cuda)"
        )
        raise MemoryError(
            f"--config {config_name}: needs about {est.total_bytes / 1e9:.1f} GB "
            f"({est.parameters / 1e6:.1f} M parameters, batch {config.train.batch_size}, "
            f"{config.model.image_size} px images); {where} has {free / 1e9:.1f} GB free: "
            f"use {hint}"
        )
    return est
