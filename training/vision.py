"""The visual encoder: uint8 RGB -> one visual token, by a ViT (timm's ViT-S/8, the paper's)
or a small ResNet with GroupNorm (timm's ResNet, diffusion_policy's image recipe: from
scratch, GroupNorm in place of BatchNorm, a spatial soft-argmax that keeps where things are).

Augmentation lives here too, because it is part of what the encoder sees in training only: a
random shift of up to `shift_pixels` (pad by replication, crop back; DrQ's and
diffusion_policy's random crop), drawn per image; evaluation and deployment see the image as
it is.
"""

from __future__ import annotations

import timm
import torch
from timm.models.resnet import BasicBlock, ResNet
from torch import nn
from torch.nn import functional as F

from uvta.training.config import ModelConfig

# Pixel statistics the encoder standardises with (ImageNet's, timm's default for this ViT);
# trained from scratch, any fixed choice works, but checkpoints depend on it staying put.
RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)


class GroupNorm16(nn.GroupNorm):
    """GroupNorm of about 16 channels a group (diffusion_policy's BatchNorm replacement)."""

    def __init__(self, channels: int, **factory: object) -> None:
        super().__init__(max(1, channels // 16), channels, **factory)  # type: ignore[arg-type]


class SpatialSoftArgmax(nn.Module):
    """(B, C, H, W) features -> (B, 2 K) expected image coordinates of K learned keypoints."""

    def __init__(self, channels: int, keypoints: int) -> None:
        super().__init__()
        self.keypoints = nn.Conv2d(channels, keypoints, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Soft-argmax of each keypoint map, in [-1, 1] image coordinates."""
        h = self.keypoints(x)
        b, k, hh, ww = h.shape
        attn = h.flatten(2).softmax(-1).view(b, k, hh, ww)
        ys = torch.linspace(-1.0, 1.0, hh, device=x.device, dtype=attn.dtype)
        xs = torch.linspace(-1.0, 1.0, ww, device=x.device, dtype=attn.dtype)
        return torch.cat([(attn.sum(2) * xs).sum(-1), (attn.sum(3) * ys).sum(-1)], dim=-1)


def _vit(cfg: ModelConfig) -> nn.Module:
    return timm.create_model(
        "vit_small_patch8_224",
        pretrained=False,
        num_classes=0,
        img_size=cfg.image_size,
        patch_size=cfg.patch_size,
        embed_dim=cfg.vit_embed_dim,
        depth=cfg.vit_depth,
        num_heads=cfg.vit_heads,
    )


def _resnet(cfg: ModelConfig) -> nn.Module:
    widths = tuple(cfg.resnet_widths)
    # Output stride 8 (the last two stages dilated, not strided): an 8 x 8 map at 64 px,
    # fine enough for the soft-argmax to say where the cup stands.
    # timm's stem_width sets only a deep stem's width (its single 7x7 stem is always 64 wide).
    stem = {"stem_type": "deep", "stem_width": widths[0] // 2} if cfg.resnet_stem == "deep" else {}
    trunk = ResNet(BasicBlock, [1, 1, 1, 1], num_classes=0, global_pool="", in_chans=3,
                   channels=widths, output_stride=8, norm_layer=GroupNorm16,
                   **stem)  # fmt: skip
    keypoints = SpatialSoftArgmax(widths[-1], cfg.resnet_keypoints)
    head = nn.Sequential(nn.Linear(2 * cfg.resnet_keypoints, cfg.vit_embed_dim), nn.Mish())
    return nn.Sequential(trunk, keypoints, head)


def random_shift(
    image: torch.Tensor, pad: int, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Each image of a uint8 (B, 3, S, S) batch moved by up to `pad` pixels (edges repeated)."""
    if pad <= 0:
        return image
    b, _, s, _ = image.shape
    padded = F.pad(image.float(), (pad, pad, pad, pad), mode="replicate")
    offsets = torch.randint(0, 2 * pad + 1, (b, 2), device=image.device, generator=generator)
    rows = offsets[:, 0, None] + torch.arange(s, device=image.device)  # (B, S)
    cols = offsets[:, 1, None] + torch.arange(s, device=image.device)
    batch = torch.arange(b, device=image.device)[:, None, None]
    out = padded.permute(0, 2, 3, 1)[batch, rows[:, :, None], cols[:, None, :]]
    return out.permute(0, 3, 1, 2).to(image.dtype)


class VisionEncoder(nn.Module):
    """uint8 (B, 3, S, S) RGB -> (B, vit_embed_dim) visual token, trained from scratch."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.image_size = cfg.image_size
        self.shift_pixels = cfg.shift_pixels
        # The attribute name is the weight files' key prefix: "vit" for the ViT (as before),
        # "resnet" for the ResNet, so a checkpoint of one never loads into the other.
        self.backbone_name = cfg.vision_encoder
        backbone = _vit(cfg) if cfg.vision_encoder == "vit" else _resnet(cfg)
        setattr(self, cfg.vision_encoder, backbone)
        scale = torch.tensor(RGB_STD).mul(255.0).view(1, 3, 1, 1)
        shift = torch.tensor(RGB_MEAN).mul(255.0).view(1, 3, 1, 1)
        # Not saved: constants of the code, so weight files hold learned tensors only.
        self.register_buffer("pixel_scale", scale, persistent=False)
        self.register_buffer("pixel_shift", shift, persistent=False)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Encode a batch of uint8 RGB images into visual tokens (shifted in training)."""
        if image.dtype != torch.uint8:
            raise TypeError(f"image must be uint8 RGB, got {image.dtype}")
        s = self.image_size
        if image.dim() != 4 or tuple(image.shape[1:]) != (3, s, s):
            raise ValueError(f"image must be (B, 3, {s}, {s}), got {tuple(image.shape)}")
        if self.training:
            image = random_shift(image, self.shift_pixels)
        x = (image.float() - self.pixel_shift) / self.pixel_scale
        return getattr(self, self.backbone_name)(x)
