"""Model and training settings of the UVTA policy, read from TOML.

A file has a `[model]` and a `[train]` table; keys left out take the defaults below
(`configs/full.toml`). Where the paper states a value (Section IV and its appendix table) the
default is the paper's; where it is silent the default is diffusion_policy's image U-Net recipe,
which the paper's action head follows. Each field's comment says which. `load_config("tiny")`
gives the small model used by tests and CPU smoke runs. Values are checked at the edge
(uvta.tomlsection): an unknown key or a value of the wrong type is a one-line `ConfigError`
naming the key, the file and its line.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from uvta.tomlsection import read_toml, section

CONFIG_DIR = Path(__file__).with_name("configs")
PACKAGED = ("full", "cpu", "tiny")
BETA_SCHEDULES = ("squaredcos_cap_v2", "linear")
VISION_ENCODERS = ("vit", "resnet", "state")
RESNET_STEMS = ("7x7", "deep")
PREDICTION_TYPES = ("epsilon", "sample")


class ConfigError(ValueError):
    """A config file problem: which file, which key, what is wrong."""


@dataclass(frozen=True)
class ModelConfig:
    """Sizes and loss weights of the UVTA model ("paper": stated in the paper; "dp": the
    diffusion_policy default, where the paper is silent; ViT-S's depth and heads are the
    standard ViT-S's)."""

    image_size: int = 224  # paper: square wrist RGB image fed to the encoder
    patch_size: int = 8  # paper: ViT-S/8
    vit_embed_dim: int = 384  # paper: the visual token
    vit_depth: int = 12  # ViT-S
    vit_heads: int = 6  # ViT-S
    # "vit" (the paper's) or "resnet": a small ResNet with GroupNorm and a spatial
    # soft-argmax, diffusion_policy's image encoder, whose token also has vit_embed_dim values.
    # "state": no image; an MLP over a simulated scene's privileged state (the ladder's first
    # learned rung, uvta.training.privileged), not deployable on a real robot.
    vision_encoder: str = "vit"
    resnet_widths: tuple[int, ...] = (32, 64, 128, 256)  # four stages of one basic block
    resnet_keypoints: int = 32  # dp: spatial soft-argmax keypoints
    # The ResNet's stem: "7x7" is timm's single 7x7 convolution, which is 64 channels wide
    # whatever the first stage's width (at 64 px it costs more than the rest of the encoder);
    # "deep" is three 3x3 convolutions of resnet_widths[0] / 2, / 2 and resnet_widths[0].
    resnet_stem: str = "7x7"
    shift_pixels: int = 0  # random shift of up to this many pixels, training only (dp: crop)
    tactile_dim: int = 20  # paper: VTPM token, 5 fingertips x 4 regions
    action_dim: int = 31  # paper: per step, wrist (first wrist_dim) then hand joints
    wrist_dim: int = 9  # paper: 3-D relative translation + 6-D rotation; then 22 joints
    horizon: int = 16  # paper: steps per action chunk and per future tactile trajectory
    unet_widths: tuple[int, ...] = (256, 512, 1024)  # paper
    unet_kernel_size: int = 5  # dp
    unet_groups: int = 8  # dp: GroupNorm groups
    diffusion_step_embed_dim: int = 256  # dp
    tactile_hidden: int = 512  # paper: condition -> hidden (Mish) -> horizon x tactile
    train_diffusion_steps: int = 50  # paper
    inference_steps: int = 16  # paper: DDIM reverse steps
    beta_schedule: str = "squaredcos_cap_v2"  # dp: the cosine schedule
    clip_sample: bool = True  # dp: clip the predicted clean chunk to [-1, 1] while sampling
    # What the U-Net is trained to output (dp's noise-scheduler option): "epsilon", the noise
    # added (dp's default), or "sample", the clean chunk itself. A small U-Net learns the
    # clean chunk far faster: predicting the noise asks it to carry the noisy input through
    # its down-sampling bottleneck, which 64 channels for 31 action values cannot do well.
    prediction_type: str = "epsilon"
    wrist_loss_weight: float = 0.5  # paper: the wrist and hand groups weigh equally
    hand_loss_weight: float = 0.5  # paper
    tactile_loss_weight: float = 0.2  # paper: lambda
    use_tactile_input: bool = True  # False: the condition is the visual token only
    use_tactile_head: bool = True  # False: no future-tactile head and no tactile loss
    use_proprio: bool = False  # True: the normalised joint state joins the condition
    proprio_dim: int = 22
    # Observation history (dp: n_obs_steps 2): the condition holds the observations of
    # obs_steps frames, obs_stride frames apart, ending with the present, each encoded alike
    # and concatenated. The stride is a replanning runner's update period (it keeps what it
    # saw at its last updates, execute_steps frames apart), so train and deploy see one
    # history; before an episode's first frame the first one stands in. 1: the present only.
    obs_steps: int = 1
    obs_stride: int = 8

    def __post_init__(self) -> None:
        vit = self.vision_encoder == "vit"  # the ViT's own constraints bind only the ViT
        checks = [
            (
                not vit or self.image_size % self.patch_size == 0,
                "image_size must be a multiple of patch_size",
            ),
            (
                not vit or self.vit_embed_dim % self.vit_heads == 0,
                "vit_embed_dim must divide by vit_heads",
            ),
            (0 < self.wrist_dim < self.action_dim, "wrist_dim must be between 0 and action_dim"),
            (len(self.unet_widths) >= 1, "unet_widths needs at least one width"),
            (
                self.horizon % 2 ** (len(self.unet_widths) - 1) == 0,
                "horizon must divide by 2 ** (len(unet_widths) - 1) (one halving per level)",
            ),
            (
                all(w % self.unet_groups == 0 for w in self.unet_widths),
                "every unet width must divide by unet_groups",
            ),
            (self.unet_kernel_size % 2 == 1, "unet_kernel_size must be odd"),
            (self.diffusion_step_embed_dim % 2 == 0, "diffusion_step_embed_dim must be even"),
            (
                1 <= self.inference_steps <= self.train_diffusion_steps,
                "inference_steps must be between 1 and train_diffusion_steps",
            ),
            (
                self.vision_encoder in VISION_ENCODERS,
                f"vision_encoder must be one of {VISION_ENCODERS}",
            ),
            (
                all(w >= 16 and w % 16 == 0 for w in self.resnet_widths)
                and len(self.resnet_widths) == 4,
                "resnet_widths must be 4 multiples of 16 (GroupNorm of 16 channels a group)",
            ),
            (self.resnet_stem in RESNET_STEMS, f"resnet_stem must be one of {RESNET_STEMS}"),
            (0 <= self.shift_pixels < self.image_size // 2, "shift_pixels must be in 0..S/2"),
            (1 <= self.obs_steps <= 8, "obs_steps must be between 1 and 8"),
            (1 <= self.obs_stride <= self.horizon, "obs_stride must be between 1 and horizon"),
            (
                self.prediction_type in PREDICTION_TYPES,
                f"prediction_type must be one of {PREDICTION_TYPES}",
            ),
            (
                self.beta_schedule in BETA_SCHEDULES,
                f"beta_schedule must be one of {BETA_SCHEDULES}",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        positive = ("image_size", "patch_size", "vit_embed_dim", "vit_depth", "vit_heads",
                    "tactile_dim", "horizon", "tactile_hidden", "proprio_dim",
                    "resnet_keypoints")  # fmt: skip
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1")

    @property
    def hand_dim(self) -> int:
        """Number of hand-joint dimensions per action step."""
        return self.action_dim - self.wrist_dim

    @property
    def condition_dim(self) -> int:
        """Width of the fused condition vector (404 with the paper's settings): one
        observation's width times obs_steps."""
        width = self.vit_embed_dim
        width += self.tactile_dim if self.use_tactile_input else 0
        width += self.proprio_dim if self.use_proprio else 0
        return width * self.obs_steps


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of one co-training run (the paper gives AdamW, batch 250 and 300
    epochs; the rest is diffusion_policy's recipe, marked "dp")."""

    batch_size: int = 250  # paper
    epochs: int = 300  # paper
    # A budget in optimiser steps instead of epochs (0: train `epochs`): the run stops after
    # this many steps, its last epoch cut short, and the schedule spans exactly these steps.
    steps: int = 0
    lr: float = 1e-4  # dp
    # AdamW as in diffusion_policy's image U-Net recipe: betas (0.95, 0.999), eps 1e-8 and
    # weight_decay 1e-6; cosine learning-rate decay after a 500-step linear warm-up.
    weight_decay: float = 1e-6
    adam_betas: tuple[float, ...] = (0.95, 0.999)
    adam_eps: float = 1e-8
    lr_warmup_steps: int = 500
    # EMA of the weights, diffusion_policy's schedule (its training config uses power 0.75):
    # decay = 1 - (1 + step / inv_gamma) ** -power, clipped to [ema_min_decay, ema_max_decay].
    ema_power: float = 0.75
    ema_inv_gamma: float = 1.0
    ema_min_decay: float = 0.0
    ema_max_decay: float = 0.9999
    ema_update_after_step: int = 0
    checkpoint_every: int = 10  # epochs
    num_workers: int = 4
    seed: int = 0
    bf16: str = "auto"  # "auto": bf16 autocast on CUDA only; "on" or "off" to force

    def __post_init__(self) -> None:
        if self.bf16 not in ("auto", "on", "off"):
            raise ValueError("bf16 must be 'auto', 'on' or 'off'")
        if len(self.adam_betas) != 2:
            raise ValueError("adam_betas must have two values")
        if not 0.0 <= self.ema_min_decay <= self.ema_max_decay <= 1.0:
            raise ValueError("need 0 <= ema_min_decay <= ema_max_decay <= 1")
        for name in ("batch_size", "epochs", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1")
        if self.steps < 0:
            raise ValueError("steps must be 0 (train by epochs) or positive")
        if self.lr <= 0 or self.num_workers < 0:
            raise ValueError("lr must be positive and num_workers not negative")

    def use_bf16(self, device_type: str) -> bool:
        """Whether to autocast to bf16 on a device of this type ("cuda", "cpu")."""
        return self.bf16 == "on" or (self.bf16 == "auto" and device_type == "cuda")


@dataclass(frozen=True)
class RunConfig:
    """Everything a training run needs besides data: the model and the optimisation."""

    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    source: str = "defaults"  # where it was read from, for messages and checkpoints

    def with_train(self, **overrides: Any) -> RunConfig:
        """This config with the given [train] values replaced (None leaves a value as is)."""
        given = {k: v for k, v in overrides.items() if v is not None}
        return dataclasses.replace(self, train=dataclasses.replace(self.train, **given))

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain tables (lists for tuples) for TOML, JSON or checkpoint metadata."""
        return {name: _table(getattr(self, name)) for name in ("model", "train")}

    def to_toml(self) -> str:
        """This config as a TOML document that `load_config` reads back unchanged."""
        lines: list[str] = []
        for name, table in self.to_dict().items():
            lines.append(f"[{name}]")
            lines += [f"{key} = {_toml_value(value)}" for key, value in table.items()]
            lines.append("")
        return "\n".join(lines)


def load_config(name_or_path: str | Path) -> RunConfig:
    """Read a packaged config ("full", "cpu", "tiny") or a user's TOML file."""
    text = str(name_or_path)
    path = CONFIG_DIR / f"{text}.toml" if text in PACKAGED else Path(text)
    if not path.exists():
        raise ConfigError(
            f"config {path}: file not found (packaged configs: {', '.join(PACKAGED)})"
        )
    doc, text = read_toml(path, lambda why: ConfigError(f"config {path}: {why}"))
    return config_from_dict(doc, str(path), text)


def config_from_dict(
    doc: dict[str, Any], source: str = "<dict>", text: str | None = None
) -> RunConfig:
    """Build a checked `RunConfig` from `{"model": {...}, "train": {...}}` tables."""
    unknown = sorted(set(doc) - {"model", "train"})
    if unknown:
        raise ConfigError(
            f"config {source}: unknown table {unknown[0]!r}; expected [model] and [train]"
        )
    where = f"config {source}"
    model = section(ModelConfig, doc.get("model", {}), "model", error=ConfigError, where=where,
                    text=text, skip=("source",))  # fmt: skip
    train = section(TrainConfig, doc.get("train", {}), "train", error=ConfigError, where=where,
                    text=text, skip=("source",))  # fmt: skip
    return RunConfig(model, train, source)


def _table(obj: Any) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(obj).items()}


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return repr(value)
