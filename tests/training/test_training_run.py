"""`uvta-train` end to end on simulated archives with the tiny config: the loss falls,
checkpoints resume exactly, every ablation runs, DDP under torchrun."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from uvta.training.checkpoint import load_checkpoint
from uvta.training.config import load_config
from uvta.training.evaluate import heldout_action_error
from uvta.training.model import UVTAPolicy
from uvta.training.train import ABLATIONS, TrainOptions, prepare_data, train
from uvta.training.unet1d import FiLMResBlock

# Recording the simulated human episode and training take minutes on a busy 2-core machine.
pytestmark = pytest.mark.timeout(900)


def _options(
    archives: list[Path], out: Path, cache: Path, **train_overrides: object
) -> TrainOptions:
    cfg = load_config("tiny")
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **train_overrides))
    return TrainOptions(archives=archives, task="liquid_transfer", out=out, config=cfg,
                        cache_dir=cache, holdout=1, log_every=1, eval_frames=32,
                        say=lambda _m: None)  # fmt: skip


def _log(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def archives(robot_dir: Path, human_dir: Path) -> list[Path]:
    return [robot_dir, human_dir]


def test_training_loss_falls_and_the_policy_is_exported(
    archives: list[Path], tmp_path_factory: pytest.TempPathFactory
) -> None:
    out = tmp_path_factory.mktemp("run")
    result = train(_options(archives, out, out / "cache", epochs=4, lr=1e-3))
    losses = [r["loss"] for r in _log(out) if "samples_per_s" in r]
    assert len(losses) == result.steps > 20
    assert np.mean(losses[-5:]) < 0.92 * np.mean(losses[:5])  # diffusion losses fall slowly
    assert result.heldout is not None and result.heldout.frames == 32
    ck = load_checkpoint(result.policy_dir, with_training_state=False)
    assert set(ck.normalizer.embodiments) == {"human", "robot"}
    splits = {r["split"] for r in ck.manifest["episodes"]}
    assert splits == {"train", "heldout"}
    assert sum(r["split"] == "heldout" and r["embodiment"] == "robot"
               for r in ck.manifest["episodes"]) == 1  # fmt: skip


def test_resume_continues_exactly(archives: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "run"
    opts = _options(archives, out, tmp_path / "cache", epochs=2)
    train(opts)
    straight = {r["step"]: r["loss"] for r in _log(out) if "samples_per_s" in r}
    first_epoch_steps = min(r["step"] for r in _log(out) if "heldout" in r)
    shutil.rmtree(out / "checkpoints" / "epoch_0002")
    (out / "train_log.jsonl").unlink()
    resumed = train(dataclasses.replace(opts, resume=True))
    again = {r["step"]: r["loss"] for r in _log(out) if "samples_per_s" in r}
    assert min(again) == first_epoch_steps + 1 and resumed.steps == max(straight)
    assert again == {s: v for s, v in straight.items() if s > first_epoch_steps}


@pytest.mark.parametrize("ablation", sorted(set(ABLATIONS) - {"full"}))
def test_every_ablation_trains(ablation: str, archives: list[Path], tmp_path: Path) -> None:
    opts = dataclasses.replace(_options(archives, tmp_path / "run", tmp_path / "cache", epochs=1),
                               ablation=ablation)  # fmt: skip
    result = train(opts)
    cfg = load_checkpoint(result.policy_dir, with_training_state=False).config.model
    assert cfg.use_tactile_head == (ablation not in ("no_tactile_prediction", "vision_only"))
    assert cfg.use_tactile_input == (ablation != "vision_only")
    assert cfg.use_proprio == (ablation == "with_proprio")
    used = {r["embodiment"] for r in json.loads((tmp_path / "run" / "dataset" /
                                                 "manifest.json").read_text())["episodes"]
            if r["split"] == "train"}  # fmt: skip
    assert used == {"human_only": {"human"}, "robot_only": {"robot"}}.get(
        ablation, {"human", "robot"}
    )


def test_human_episode_count_for_the_scaling_study(archives: list[Path], tmp_path: Path) -> None:
    opts = dataclasses.replace(_options(archives, tmp_path / "run", tmp_path / "cache", epochs=1),
                               human_episodes=0)  # fmt: skip
    train(opts)
    manifest = json.loads((tmp_path / "run" / "dataset" / "manifest.json").read_text())
    assert {r["embodiment"] for r in manifest["episodes"] if r["split"] == "train"} == {"robot"}
    with pytest.raises(Exception, match="only 1 human"):
        train(dataclasses.replace(opts, human_episodes=5))


def test_ddp_under_torchrun(archives: list[Path], tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
           "-m", "uvta.training.cli", "--archives", *map(str, archives),
           "--task", "liquid_transfer",
           "--out", str(tmp_path / "run"), "--config", "tiny", "--epochs", "1",
           "--cache", str(tmp_path / "cache"), "--holdout", "1"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("trained 1 epochs") == 1  # rank 0 reports, rank 1 does not
    assert load_checkpoint(tmp_path / "run" / "checkpoints" / "epoch_0001").trainer_state


def test_heldout_error_with_shuffled_observations(archives: list[Path], tmp_path: Path) -> None:
    """The shuffled score moves with a policy that reads its inputs and not with one that
    cannot (its FiLM layers cut from the observation), on the same sampling noise."""
    options = _options(archives, tmp_path / "run", tmp_path / "cache")
    data = prepare_data(options, options.config)
    assert data.heldout is not None
    torch.manual_seed(0)
    model = UVTAPolicy(options.config.model)
    reads = heldout_action_error(model, data.heldout, max_frames=24)
    assert abs(reads.shuffled_mse - reads.normalised_mse) > 1e-4
    step_dim = options.config.model.diffusion_step_embed_dim
    with torch.no_grad():
        for block in model.unet.modules():
            if isinstance(block, FiLMResBlock):
                block.film[1].weight[:, step_dim:] = 0.0
    blind = heldout_action_error(model, data.heldout, max_frames=24)
    assert blind.shuffled_mse == pytest.approx(blind.normalised_mse, rel=1e-5)
    assert blind.as_dict()["shuffled_mse"] == blind.shuffled_mse
