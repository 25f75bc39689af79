"""The privileged state of the ladder's first learned rung: its values, worked by hand, and the
same state reaching the policy through the training cache and through the simulated robot."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from uvta.sim.mujoco_controller import run_scripted
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import Layout
from uvta.sim.robot_episodes import RobotSimOptions, session_metadata, write_log
from uvta.training.cache import EpisodeCache
from uvta.training.config import load_config
from uvta.training.dataset import DatasetError, UVTADataset, fit_normalizer, load_episodes
from uvta.training.model import UVTAPolicy
from uvta.training.policy import Observation, PolicyError, PolicyRunner
from uvta.training.privileged import privileged_state, scene_points


def test_state_values_worked_by_hand() -> None:
    cup, bowl = scene_points({"cup_xy": "[0.3, 0.0]", "bowl_xy": "[0.35, 0.25]"})
    assert cup.tolist() == [0.3, 0.0, 0.06] and bowl.tolist() == [0.35, 0.25, 0.0]
    wrist = np.eye(4)
    wrist[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 degrees about z
    wrist[:3, 3] = [0.1, 0.0, 0.2]
    s = privileged_state(wrist, cup, bowl)
    # cup - wrist = (0.2, 0, -0.14) in the world; the wrist's x is world y, its y world -x
    np.testing.assert_allclose(s[:3], [0.0, -0.2, -0.14], atol=1e-7)
    np.testing.assert_allclose(s[3:6], [0.25, -0.25, -0.2], atol=1e-7)
    np.testing.assert_allclose(s[6:], [0, 1, 0, -1, 0, 0], atol=1e-7)  # columns x then y
    assert s.shape == (12,)  # relative only: no world position
    with pytest.raises(ValueError, match="not a simulated episode"):
        scene_points({})


def test_the_state_is_the_same_in_training_and_deployment(tmp_path: Path) -> None:
    robot = SimRobot(320, 240, render=True, seed=4)
    run_scripted(robot, Layout.sample(4), duration_s=1.5)
    options = RobotSimOptions(seed=4, duration_s=1.5, camera_width=320, camera_height=240)
    meta = session_metadata(options, "liquid_transfer", "ep", "test", "2026-12-18T10:00:00")
    write_log(tmp_path / "archives" / "ep.mcap", robot.log, options, meta)
    cache = EpisodeCache(tmp_path / "cache", image_size=64)
    (episode,) = load_episodes([tmp_path / "archives"], cache, progress=lambda _m: None).episodes
    norm = fit_normalizer([episode])
    data = UVTADataset([episode], norm, state=True)
    tiny = load_config("tiny")
    cfg = dataclasses.replace(tiny, model=dataclasses.replace(tiny.model, vision_encoder="state"))
    runner = PolicyRunner(UVTAPolicy(cfg.model), norm, cfg)
    times = np.asarray(episode["times_ns"])
    for k in (0, 20, 40):
        # the logged period at the cached frame's time (both at 30 Hz from the same start)
        period = int(np.rint((times[k] - times[0]) / 1e9 * 30))
        deployed = runner.model_inputs(robot.observation_of(robot.log.steps[period]))["state"][0]
        trained = data[int(np.flatnonzero(data.frame_of == k)[0])]["state"]
        torch.testing.assert_close(deployed, trained, atol=2e-3, rtol=0)
    chunk = runner.act(robot.observe())
    assert np.isfinite(chunk.joint_targets).all()
    blind = Observation(np.zeros((240, 320, 3), np.uint8), np.zeros(20), np.eye(4))
    with pytest.raises(PolicyError, match="privileged"):
        runner.act(blind)


def test_a_recorded_human_episode_has_no_privileged_state(tmp_path: Path, human_dir: Path) -> None:
    cache = EpisodeCache(tmp_path / "cache", image_size=64)
    (episode,) = load_episodes([human_dir], cache, progress=lambda _m: None).episodes
    assert episode.meta["scene"] == {}
    with pytest.raises(DatasetError, match="simulated robot episodes only"):
        UVTADataset([episode], fit_normalizer([episode]), state=True)
