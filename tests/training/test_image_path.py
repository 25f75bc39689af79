"""One image path: a recorded frame reaches the policy as the same bytes through the training
cache and through deployment (the simulated robot's camera decoded as deployed, then
PolicyRunner.model_inputs)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from uvta.sim.mujoco_controller import run_scripted
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import Layout
from uvta.sim.robot_episodes import RobotSimOptions, session_metadata, write_log
from uvta.training.cache import EpisodeCache
from uvta.training.config import load_config
from uvta.training.dataset import fit_normalizer, load_episodes
from uvta.training.model import UVTAPolicy
from uvta.training.policy import PolicyRunner


def test_a_recorded_frame_is_the_same_policy_input_in_training_and_deployment(
    tmp_path: Path,
) -> None:
    cfg = load_config("cpu")  # 80 px from 640 x 480: the resize that used to differ
    robot = SimRobot(640, 480, render=True, seed=3)
    run_scripted(robot, Layout.sample(3), duration_s=1.5)
    options = RobotSimOptions(seed=3, duration_s=1.5)
    meta = session_metadata(options, "liquid_transfer", "ep", "test", "2026-12-18T10:00:00")
    write_log(tmp_path / "archives" / "ep.mcap", robot.log, options, meta)
    cache = EpisodeCache(tmp_path / "cache", image_size=cfg.model.image_size)
    (episode,) = load_episodes([tmp_path / "archives"], cache, progress=lambda _m: None).episodes
    runner = PolicyRunner(UVTAPolicy(cfg.model), fit_normalizer([episode]), cfg)

    # The logged period whose image each cached frame holds, from the image's capture time.
    capture = np.asarray(episode["times_ns"]) + np.asarray(episode["image_offset_ns"])
    periods = np.rint((capture - capture[0]) / 1e9 * 30).astype(int)
    assert len(set(periods)) > 30  # many different frames, not one repeated
    for k in range(0, len(periods), 7):
        step = robot.log.steps[periods[k]]
        deployed = runner.model_inputs(robot.observation_of(step))["image"][0]
        trained = torch.from_numpy(np.array(episode["images"][k]))  # a copy: the cache is read-only
        assert torch.equal(deployed, trained), f"cached frame {k}: the two paths differ"
