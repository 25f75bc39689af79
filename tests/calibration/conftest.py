"""Simulated calibration data shared by the calibration tests (rendered once per session)."""

import json
from pathlib import Path

import pytest

from uvta.sim.calibration_episode import SimEpisodeConfig, SimEpisodeTruth, sim_episode
from uvta.sim.calibration_views import SimConfig, SimViews, simulate_views, write_images
from uvta.sim.scene import WRIST_T_CAMERA


@pytest.fixture(scope="session")
def sim_views() -> SimViews:
    """18 good views, 2 motion-blurred and 2 mostly out of the image (seed 0)."""
    return simulate_views(SimConfig(seed=0))


@pytest.fixture(scope="session")
def image_folder(sim_views: SimViews, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The views as a user brings them: a folder of PNG and JPEG files."""
    folder = tmp_path_factory.mktemp("views")
    write_images(sim_views, folder, ("png", "jpg"))
    return folder


@pytest.fixture(scope="session")
def episode(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SimEpisodeTruth]:
    """A calibration episode: board on the table, wrist around it, trackers at 100 Hz."""
    path = tmp_path_factory.mktemp("episode") / "calibration.mcap"
    return path, sim_episode(path, SimEpisodeConfig(seed=0))


@pytest.fixture(scope="session")
def robot_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The robot's camera-to-end-effector transform (the simulated rig's wrist_T_camera)."""
    path = tmp_path_factory.mktemp("robot") / "robot_camera.json"
    path.write_text(json.dumps({"ee_T_camera": WRIST_T_CAMERA.tolist()}))
    return path
