"""The visual encoder: a ViT (timm's ViT-S/8 by default) from uint8 RGB to one token."""

from __future__ import annotations

import timm
import torch
from torch import nn

from uvta.training.config import ModelConfig

# Pixel statistics the encoder standardises with (ImageNet's, timm's default for this ViT);
# trained from scratch, any fixed choice works, but checkpoints depend on it staying put.
RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)


class VisionEncoder(nn.Module):
    """uint8 (B, 3, S, S) RGB -> (B, vit_embed_dim) class token of a ViT trained from scratch."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.image_size = cfg.image_size
        self.vit = timm.create_model(
            "vit_small_patch8_224",
            pretrained=False,
            num_classes=0,
            img_size=cfg.image_size,
            patch_size=cfg.patch_size,
            embed_dim=cfg.vit_embed_dim,
            depth=cfg.vit_depth,
            num_heads=cfg.vit_heads,
        )
        scale = torch.tensor(RGB_STD).mul(255.0).view(1, 3, 1, 1)
        shift = torch.tensor(RGB_MEAN).mul(255.0).view(1, 3, 1, 1)
        # Not saved: constants of the code, so weight files hold learned tensors only.
        self.register_buffer("pixel_scale", scale, persistent=False)
        self.register_buffer("pixel_shift", shift, persistent=False)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Encode a batch of uint8 RGB images into visual tokens."""
        if image.dtype != torch.uint8:
            raise TypeError(f"image must be uint8 RGB, got {image.dtype}")
        s = self.image_size
        if image.dim() != 4 or tuple(image.shape[1:]) != (3, s, s):
            raise ValueError(f"image must be (B, 3, {s}, {s}), got {tuple(image.shape)}")
        x = (image.float() - self.pixel_shift) / self.pixel_scale
        return self.vit(x)
