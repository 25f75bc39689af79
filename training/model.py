"""The UVTA policy: visual-tactile condition, diffusion action head and tactile world head.

A ViT (or a small ResNet) maps the wrist image to a visual token; the 20-D tactile token
(and, with `use_proprio`, the normalised joint state) is concatenated to it (early fusion,
404-D with the paper's settings). A FiLM 1-D U-Net predicts the noise (or, with
prediction_type "sample", the clean chunk) of a normalised horizon x 31 action chunk given
that condition; a two-layer MLP regresses the future tactile trajectory from the same,
noise-free condition. Its loss reaches the encoder, never the diffusion.

Batch contract (from the data side): `image` uint8 (B, 3, S, S) RGB; `tactile` float (B, 20)
in [-1, 1]; `action` float (B, H, 31) normalised; `action_mask` bool (B, H), True on real
steps; `tactile_target` float (B, H, 20); `tactile_mask` bool (B, H); `proprio` float (B, 22);
`embodiment` int64 (B,), 0 human, 1 robot (normalisation is per embodiment, done before).
With an observation history (`obs_steps` n > 1) the observation fields (image, tactile,
proprio, state) have a history axis after the batch axis, (B, n, ...), oldest first.
"""

from __future__ import annotations

import torch
from torch import nn

from uvta.training.config import ModelConfig
from uvta.training.diffusion import NoiseSchedule
from uvta.training.privileged import STATE_DIM
from uvta.training.unet1d import ConditionalUnet1D
from uvta.training.vision import VisionEncoder


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the (B, H) steps where mask is True and all last-axis dims."""
    err = (pred.float() - target.float()).square().mean(dim=-1)
    m = mask.to(err.dtype)
    return (err * m).sum() / m.sum().clamp(min=1.0)


def hold_last_valid(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """x (B, H, D) with every padded step (mask False) replaced by the last real step before it."""
    steps = torch.arange(x.shape[1], device=x.device).expand(x.shape[0], -1)
    src = torch.where(mask, steps, torch.zeros_like(steps)).cummax(dim=1).values
    return x.gather(1, src.unsqueeze(-1).expand_as(x))


class UVTAPolicy(nn.Module):
    """Unified visual-tactile-action model: `loss(batch)` to train, `sample(...)` to act."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.state_input = cfg.vision_encoder == "state"
        self.vision: nn.Module = (
            nn.Sequential(nn.Linear(STATE_DIM, 256), nn.Mish(), nn.Linear(256, cfg.vit_embed_dim))
            if self.state_input
            else VisionEncoder(cfg)
        )
        self.unet = ConditionalUnet1D(
            channels=cfg.action_dim,
            cond_dim=cfg.condition_dim,
            widths=cfg.unet_widths,
            kernel=cfg.unet_kernel_size,
            groups=cfg.unet_groups,
            step_dim=cfg.diffusion_step_embed_dim,
        )
        self.tactile_head: nn.Module | None = None
        if cfg.use_tactile_head:
            self.tactile_head = nn.Sequential(
                nn.Linear(cfg.condition_dim, cfg.tactile_hidden),
                nn.Mish(),
                nn.Linear(cfg.tactile_hidden, cfg.horizon * cfg.tactile_dim),
            )
        self.noise = NoiseSchedule(cfg.beta_schedule, cfg.train_diffusion_steps)

    def encode(
        self,
        image: torch.Tensor,
        tactile: torch.Tensor,
        proprio: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The fused condition (B, condition_dim): visual token [+ tactile] [+ proprio].

        A privileged-state model (vision_encoder "state") encodes `state` in place of the image.
        With a history, each of its observations is encoded alike and the conditions joined."""
        n = self.cfg.obs_steps
        if n > 1:
            if image.dim() != 5 or image.shape[1] != n:
                raise ValueError(f"obs_steps {n}: image must be (B, {n}, 3, S, S), "
                                 f"got {tuple(image.shape)}")  # fmt: skip

            def flat(x: torch.Tensor | None) -> torch.Tensor | None:
                return None if x is None else x.flatten(0, 1)

            cond = self._encode_one(flat(image), flat(tactile), flat(proprio), flat(state))
            return cond.reshape(image.shape[0], -1)
        return self._encode_one(image, tactile, proprio, state)

    def _encode_one(
        self,
        image: torch.Tensor,
        tactile: torch.Tensor,
        proprio: torch.Tensor | None,
        state: torch.Tensor | None,
    ) -> torch.Tensor:
        if self.state_input:
            if state is None:
                raise ValueError("this model conditions on the privileged state; pass it")
            parts = [self.vision(state.float())]
        else:
            parts = [self.vision(image)]
        if self.cfg.use_tactile_input:
            parts.append(tactile.to(parts[0].dtype))
        if self.cfg.use_proprio:
            if proprio is None:
                raise ValueError("this model conditions on proprio (use_proprio); pass it")
            parts.append(proprio.to(parts[0].dtype))
        return torch.cat(parts, dim=-1)

    def _tactile(self, cond: torch.Tensor) -> torch.Tensor:
        assert self.tactile_head is not None
        return self.tactile_head(cond).view(-1, self.cfg.horizon, self.cfg.tactile_dim)

    def loss(
        self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None
    ) -> dict[str, torch.Tensor]:
        """Training loss and its parts ("loss", "wrist", "hand", "tactile"), masked means."""
        cfg = self.cfg
        cond = self.encode(batch["image"], batch["tactile"], batch.get("proprio"),
                           batch.get("state"))  # fmt: skip
        mask = batch["action_mask"]
        # Padded steps carry no target; holding the last real action there (as the episode
        # end would) makes the loss independent of whatever the padding holds, since the
        # U-Net's convolutions mix neighbouring steps.
        x0 = hold_last_valid(batch["action"].float(), mask)
        eps = torch.randn(x0.shape, device=x0.device, generator=generator)
        k = self.noise.sample_steps(x0.shape[0], x0.device, generator)
        out = self.unet(self.noise.add_noise(x0, eps, k), k, cond)
        target = self.noise.target(x0, eps, cfg.prediction_type)
        w = cfg.wrist_dim
        wrist = masked_mse(out[..., :w], target[..., :w], mask)
        hand = masked_mse(out[..., w:], target[..., w:], mask)
        total = cfg.wrist_loss_weight * wrist + cfg.hand_loss_weight * hand
        if self.tactile_head is not None:
            tactile = masked_mse(
                self._tactile(cond), batch["tactile_target"], batch["tactile_mask"]
            )
            total = total + cfg.tactile_loss_weight * tactile
        else:
            tactile = torch.zeros((), device=x0.device)
        return {"loss": total, "wrist": wrist.detach(), "hand": hand.detach(),
                "tactile": tactile.detach()}  # fmt: skip

    def forward(
        self, batch: dict[str, torch.Tensor], generator: torch.Generator | None = None
    ) -> dict[str, torch.Tensor]:
        """Same as `loss`: call the module (or its DistributedDataParallel wrapper) to train."""
        return self.loss(batch, generator)

    @torch.no_grad()
    def sample(
        self,
        image: torch.Tensor,
        tactile: torch.Tensor,
        proprio: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        state: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """A normalised action chunk (B, horizon, action_dim) by DDIM (cfg.inference_steps)."""
        cond = self.encode(image, tactile, proprio, state)
        shape = (cond.shape[0], self.cfg.horizon, self.cfg.action_dim)
        return self.noise.ddim_sample(
            lambda x, k: self.unet(x, k, cond),
            shape,
            self.cfg.inference_steps,
            device=cond.device,
            generator=generator,
            clip_sample=self.cfg.clip_sample,
            prediction_type=self.cfg.prediction_type,
        )

    @torch.no_grad()
    def predict_tactile(
        self,
        image: torch.Tensor,
        tactile: torch.Tensor,
        proprio: torch.Tensor | None = None,
        state: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The tactile head's normalised future trajectory (B, horizon, tactile_dim)."""
        if self.tactile_head is None:
            raise RuntimeError("this model has no tactile head (use_tactile_head is false)")
        return self._tactile(self.encode(image, tactile, proprio, state))

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per part: vision, unet, tactile_head and total."""

        def count(m: nn.Module | None) -> int:
            return 0 if m is None else sum(p.numel() for p in m.parameters())

        parts = {"vision": count(self.vision), "unet": count(self.unet),
                 "tactile_head": count(self.tactile_head)}  # fmt: skip
        return {**parts, "total": count(self)}
