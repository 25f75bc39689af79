"""UVTA model/training configs: packaged files, defaults and errors at the edge."""

from __future__ import annotations

import dataclasses
from pathlib import Path

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

import pytest

from uvta.training.config import (
    ConfigError,
    ModelConfig,
    RunConfig,
    TrainConfig,
    config_from_dict,
    load_config,
)

ROOT = Path(__file__).resolve().parents[2]


def test_full_is_the_paper_and_the_defaults() -> None:
    cfg = load_config("full")
    assert cfg.model == ModelConfig() and cfg.train == TrainConfig()
    m = cfg.model
    assert (m.image_size, m.patch_size, m.vit_embed_dim, m.vit_depth, m.vit_heads) == (
        224, 8, 384, 12, 6)  # fmt: skip
    assert (m.tactile_dim, m.action_dim, m.wrist_dim, m.hand_dim, m.horizon) == (20, 31, 9, 22, 16)
    assert m.unet_widths == (256, 512, 1024) and m.condition_dim == 404
    assert (m.train_diffusion_steps, m.inference_steps) == (50, 16)
    assert (m.wrist_loss_weight, m.hand_loss_weight, m.tactile_loss_weight) == (0.5, 0.5, 0.2)
    assert (cfg.train.batch_size, cfg.train.epochs, cfg.train.lr) == (250, 300, 1e-4)
    assert (cfg.train.ema_power, cfg.train.ema_max_decay) == (0.75, 0.9999)


def test_full_file_lists_every_key() -> None:
    text = (ROOT / "training" / "configs" / "full.toml").read_text()
    for f in [*dataclasses.fields(ModelConfig), *dataclasses.fields(TrainConfig)]:
        assert f"\n{f.name} = " in text, f.name


def test_tiny() -> None:
    cfg = load_config("tiny")
    m = cfg.model
    assert (m.image_size, m.patch_size, m.vit_embed_dim, m.vit_depth, m.vit_heads) == (
        64, 16, 64, 2, 2)  # fmt: skip
    assert m.unet_widths == (64,) and m.diffusion_step_embed_dim == 32
    assert m.tactile_hidden == 64 and m.condition_dim == 84
    assert (m.action_dim, m.horizon, m.inference_steps) == (31, 16, 16)
    assert (cfg.train.batch_size, cfg.train.epochs) == (32, 5)


def test_user_file_and_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text("[model]\nuse_proprio = true\nunet_widths = [64, 128]\n[train]\nlr = 3e-4\n")
    cfg = load_config(str(path))
    assert cfg.model.use_proprio and cfg.model.condition_dim == 426
    assert cfg.model.unet_widths == (64, 128) and cfg.train.lr == 3e-4
    assert cfg.model.image_size == 224  # unlisted keys keep the defaults
    again = tmp_path / "again.toml"
    again.write_text(cfg.to_toml())
    back = load_config(again)
    assert (back.model, back.train) == (cfg.model, cfg.train)


def test_int_is_accepted_for_float(tmp_path: Path) -> None:
    cfg = config_from_dict({"train": {"lr": 1, "ema_inv_gamma": 2}})
    assert isinstance(cfg.train.lr, float) and cfg.train.ema_inv_gamma == 2.0


@pytest.mark.parametrize(
    ("body", "words"),
    [
        ("[model]\nimage_sise = 64\n", ["image_sise", "unknown key"]),
        ("[train]\nbatch_size = 2.5\n", ["batch_size", "int"]),
        ("[model]\nvit_depth = true\n", ["vit_depth", "int"]),
        ("[model]\nuse_proprio = 1\n", ["use_proprio", "true/false"]),
        ('[model]\nunet_widths = [32, "64"]\n', ["unet_widths"]),
        ("[model]\nunet_widths = 32\n", ["unet_widths"]),
        ("[model]\nbeta_schedule = 3\n", ["beta_schedule", "str"]),
        ("[optim]\nlr = 1\n", ["optim", "unknown table"]),
        ("[model]\nhorizon = 10\n", ["horizon"]),
        ("[model]\ninference_steps = 60\n", ["inference_steps"]),
        ('[train]\nbf16 = "maybe"\n', ["bf16"]),
        ("[model\n", ["not valid TOML"]),
    ],
)
def test_errors_name_key_and_file(tmp_path: Path, body: str, words: list[str]) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(body)
    with pytest.raises(ConfigError) as e:
        load_config(str(path))
    message = str(e.value)
    assert "\n" not in message and str(path) in message
    for w in words:
        assert w in message


def test_cpu_recipe() -> None:
    cfg = load_config("cpu")
    m = cfg.model
    assert m.vision_encoder == "resnet" and cfg.train.steps > 0
    assert m.prediction_type == "sample" and load_config("full").model.prediction_type == "epsilon"
    with pytest.raises(ValueError, match="prediction_type must be one of"):
        dataclasses.replace(m, prediction_type="v_prediction")
    assert load_config("full").model.vision_encoder == "vit"  # the paper's stays the paper's
    with pytest.raises(ValueError, match="4 multiples of 16"):
        dataclasses.replace(m, resnet_widths=(32, 64, 128))


def test_missing_file_names_packaged() -> None:
    with pytest.raises(ConfigError, match="full, cpu, tiny"):
        load_config("small")


def test_bf16_auto_on_gpu_only() -> None:
    assert TrainConfig().use_bf16("cuda") and not TrainConfig().use_bf16("cpu")
    assert not TrainConfig(bf16="off").use_bf16("cuda") and TrainConfig(bf16="on").use_bf16("cpu")


def test_run_config_dict() -> None:
    d = RunConfig().to_dict()
    assert d["model"]["unet_widths"] == [256, 512, 1024] and d["train"]["batch_size"] == 250
    assert config_from_dict(d).model == ModelConfig()


def test_packaged_in_pyproject() -> None:
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text())
    data = doc["tool"]["setuptools"]["package-data"]["uvta.training"]
    assert "configs/*.toml" in data and "*.toml" in data  # configs and the VTPM layout
