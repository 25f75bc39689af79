"""The optional observation history (`obs_steps`, `obs_stride`): the dataset serves the
frames a replanning runner would have seen, the model encodes each alike, and the runner keeps
the inputs of its last updates (and refuses a replanning period the history was not made for)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from uvta.sim.mujoco_controller import start_episode
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import Layout
from uvta.training.cache import EpisodeCache
from uvta.training.config import RunConfig, load_config
from uvta.training.dataset import UVTADataset, fit_normalizer, load_episodes
from uvta.training.model import UVTAPolicy
from uvta.training.policy import PolicyError, PolicyRunner, RunnerOptions


def _history_config(steps: int, stride: int) -> RunConfig:
    tiny = load_config("tiny")
    model = dataclasses.replace(tiny.model, obs_steps=steps, obs_stride=stride)
    return dataclasses.replace(tiny, model=model)


@pytest.fixture(scope="module")
def episodes(robot_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> list:
    cache = EpisodeCache(tmp_path_factory.mktemp("cache"), image_size=64)
    return load_episodes([robot_dir], cache, progress=lambda _: None).episodes


def test_the_dataset_serves_frames_a_stride_apart_and_repeats_the_first(episodes: list) -> None:
    norm = fit_normalizer(episodes)
    ds = UVTADataset(episodes, norm, obs_steps=3, obs_stride=4)
    present = UVTADataset(episodes, norm)
    picks = [0, 1, 5, 9, len(ds) - 1]
    batch, now = ds.__getitems__(picks), present.__getitems__(picks)
    assert batch["image"].shape == (5, 3, 3, 64, 64) and batch["tactile"].shape == (5, 3, 20)
    assert torch.equal(batch["image"][:, -1], now["image"])  # the newest is the sample's own
    assert torch.equal(batch["action"], now["action"])  # targets have no history
    for row, i in enumerate(picks):
        ep, f = episodes[ds.episode_of[i]], int(ds.frame_of[i])
        for j, back in enumerate((8, 4, 0)):  # read from the cache itself, not through ds
            frame = max(f - back, 0)
            assert np.array_equal(batch["image"][row, j].numpy(), ep["images"][frame])
            token = norm.normalize(ep.embodiment, "tactile", np.asarray(ep["tactile"][frame]))
            assert np.allclose(batch["tactile"][row, j].numpy(), token)


def test_a_history_model_trains_and_samples(episodes: list) -> None:
    cfg = _history_config(2, 8)
    assert cfg.model.condition_dim == 2 * load_config("tiny").model.condition_dim
    ds = UVTADataset(episodes, fit_normalizer(episodes), obs_steps=2, obs_stride=8)
    torch.manual_seed(0)
    model = UVTAPolicy(cfg.model)
    batch = ds.__getitems__(list(range(0, 64, 4)))
    loss = model.loss(batch)["loss"]
    loss.backward()
    assert torch.isfinite(loss)
    assert all(p.grad is not None for p in model.unet.parameters())
    chunk = model.sample(batch["image"][:2], batch["tactile"][:2], batch["proprio"][:2])
    assert chunk.shape == (2, 16, 31)
    with pytest.raises(ValueError, match="obs_steps 2: image must be"):
        model.encode(batch["image"][:, -1], batch["tactile"][:, -1])


def test_the_runner_keeps_its_last_updates_and_refuses_another_period(episodes: list) -> None:
    cfg = _history_config(2, 8)
    norm = fit_normalizer(episodes)
    model = UVTAPolicy(cfg.model)
    with pytest.raises(PolicyError, match="execute 8 steps per plan, not 4"):
        PolicyRunner(model, norm, cfg, RunnerOptions(execute_steps=4))
    runner = PolicyRunner(model, norm, cfg, RunnerOptions(execute_steps=8, device="cpu"))
    robot = SimRobot(320, 240, render=True)
    layout = Layout.sample(5)
    start_episode(robot, layout)
    runner.reset()
    first = robot.observe()
    chunk = runner.act(first)
    assert len(runner.history) == 2 and runner.history[0] is runner.history[1]
    robot.execute(chunk.wrist_targets[:8], chunk.joint_targets[:8])
    second = robot.observe()
    runner.act(second)
    old, new = runner.history
    assert torch.equal(old["image"], runner.model_inputs(first)["image"])
    assert torch.equal(new["image"], runner.model_inputs(second)["image"])
    assert not torch.equal(old["image"], new["image"])  # the hand moved between updates
    runner.reset()
    assert runner.history == []
