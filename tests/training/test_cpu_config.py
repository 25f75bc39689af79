"""`uvta-train --config cpu` end to end, kept working by one tiny run: the packaged CPU recipe
(ResNet encoder with a deep stem, two-frame history, step budget) trains through the command
line for a step budget, saves a policy, and that policy acts in the simulated robot."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from uvta.sim.mujoco_controller import start_episode
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import Layout
from uvta.training.config import load_config
from uvta.training.policy import PolicyRunner
from uvta.training.vision import VisionEncoder, random_shift

pytestmark = pytest.mark.timeout(600)


def test_random_shift_moves_each_image_and_keeps_its_pixels() -> None:
    image = torch.arange(2 * 3 * 8 * 8, dtype=torch.int64).remainder(251).to(torch.uint8)
    image = image.view(2, 3, 8, 8)
    shifted = random_shift(image, 2, torch.Generator().manual_seed(1))
    assert shifted.shape == image.shape and shifted.dtype == torch.uint8
    for b in range(2):  # each output is a window of the edge-padded input
        padded = torch.nn.functional.pad(image[b : b + 1].float(), (2, 2, 2, 2), mode="replicate")
        windows = [padded[0, :, dy : dy + 8, dx : dx + 8].to(torch.uint8)
                   for dy in range(5) for dx in range(5)]  # fmt: skip
        assert any(torch.equal(w, shifted[b]) for w in windows)
    assert torch.equal(random_shift(image, 0), image)


def test_resnet_stems_have_the_widths_they_say() -> None:
    """timm's single 7x7 stem is 64 wide whatever the first stage's width (so the "7x7" stem
    of earlier checkpoints still loads); the deep stem follows resnet_widths[0]."""
    m = load_config("cpu").model
    assert m.resnet_stem == "deep"
    deep = VisionEncoder(m).resnet[0]
    widths = [c.out_channels for c in deep.conv1 if isinstance(c, torch.nn.Conv2d)]
    assert widths == [m.resnet_widths[0] // 2, m.resnet_widths[0] // 2, m.resnet_widths[0]]
    assert deep.layer1[0].downsample is None  # the stem already has the stage's width
    wide = VisionEncoder(dataclasses.replace(m, resnet_stem="7x7")).resnet[0]
    assert wide.conv1.out_channels == 64 and wide.conv1.kernel_size == (7, 7)
    image = torch.zeros(2, 3, m.image_size, m.image_size, dtype=torch.uint8)
    assert VisionEncoder(m)(image).shape == (2, m.vit_embed_dim)
    with pytest.raises(ValueError, match="resnet_stem must be one of"):
        dataclasses.replace(m, resnet_stem="5x5")


def test_the_cpu_recipe_trains_for_a_step_budget_and_acts(
    make_robot_episode,
    tmp_path: Path,
) -> None:
    make_robot_episode(tmp_path / "archives" / "ep.mcap", seed=2, duration_s=2.0)
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "uvta.training.cli", "--archives", str(tmp_path / "archives"),
           "--task", "liquid_transfer", "--out", str(out), "--config", "cpu", "--steps", "3",
           "--batch-size", "8", "--lr", "5e-4", "--cache", str(tmp_path / "cache")]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=500)
    assert done.returncode == 0, done.stderr
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert max(r["step"] for r in log) == 3  # the budget, not the config's 10,000
    runner = PolicyRunner.load(out / "policy")
    cfg = runner.config
    assert cfg.model.vision_encoder == "resnet" and cfg.train.lr == 5e-4
    assert cfg.model == load_config("cpu").model
    robot = SimRobot(320, 240, render=True)
    layout = Layout.sample(5)
    start_episode(robot, layout)
    chunk = runner.act(robot.observe())
    assert chunk.wrist_targets.shape == (16, 4, 4) and np.isfinite(chunk.joint_targets).all()
