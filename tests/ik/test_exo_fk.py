"""Exoskeleton FK: encoder angles -> fingertip poses in the exo base and the palm frame."""

from pathlib import Path

import numpy as np
import pytest

from uvta.hand import FINGERS
from uvta.ik.exo_fk import DEFAULT_EXO, ExoModelError, load_exo
from uvta.ik.hand import load_hand
from uvta.sim.scene import Scene


def test_straight_finger_reaches_its_summed_links_along_the_finger() -> None:
    exo = load_exo()
    index = exo.fingers[FINGERS.index("index")]
    length = sum(j.link[2] for j in index.joints) + index.tip[2]
    tips = exo.fingertips(np.zeros(22), frame="exo")
    expected = index.base[:3, 3] + index.base[:3, :3] @ [0.0, 0.0, length]
    assert np.allclose(tips[1], expected, atol=1e-12)
    in_palm = exo.palm_T_exo @ np.r_[expected, 1.0]
    assert np.allclose(exo.fingertips(np.zeros(22))[1], in_palm[:3], atol=1e-12)


def test_flexing_the_mcp_a_quarter_turn_points_the_finger_palmar() -> None:
    exo = load_exo()
    index = exo.fingers[1]
    length = sum(j.link[2] for j in index.joints)
    angles = np.zeros(22)
    angles[index.joints[0].encoder] = np.pi / 2
    pose = exo.fingertip_poses(angles, frame="exo")[1]
    assert np.allclose(pose[:3, 3], index.base[:3, 3] + [length, 0.0, 0.0], atol=1e-12)
    assert np.allclose(pose[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)  # z along the distal phalanx


def test_zero_offsets_and_gain_map_encoders_to_joints(tmp_path: Path) -> None:
    exo = load_exo()
    rng = np.random.default_rng(3)
    a = rng.uniform(-0.3, 1.2, (20, 22))
    zero = rng.uniform(-0.2, 0.2, 22)
    shifted = exo.with_calibration(zero=zero)
    assert np.allclose(shifted.fingertip_poses(a + zero), exo.fingertip_poses(a), atol=1e-12)
    # A linkage that turns its joint backwards, twice as far: gain -2.
    text = DEFAULT_EXO.read_text().replace(
        'name = "index_PIP"\n  encoder = 7', 'name = "index_PIP"\n  encoder = 7\n  gain = -2.0'
    )
    (tmp_path / "exo.toml").write_text(text)
    geared = load_exo(tmp_path / "exo.toml")
    b = a.copy()
    b[:, 7] = -2.0 * a[:, 7]
    assert np.allclose(geared.fingertip_poses(a), exo.fingertip_poses(b), atol=1e-12)


def test_calibration_moves_every_fingertip_rigidly() -> None:
    exo = load_exo()
    t = np.eye(4)
    t[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    t[:3, 3] = [0.01, -0.02, 0.03]
    a = Scene().joints(2.5)
    in_exo = exo.fingertip_poses(a, frame="exo")
    assert np.allclose(exo.with_calibration(palm_T_exo=t).fingertip_poses(a), t @ in_exo)
    with pytest.raises(ValueError, match="rigid"):
        exo.with_calibration(palm_T_exo=np.diag([2.0, 1.0, 1.0, 1.0]))


def test_batches_and_frames_are_proper_poses() -> None:
    exo = load_exo()
    scene = Scene()
    a = np.array([scene.joints(t) for t in np.linspace(0.0, 8.0, 50)])
    poses = exo.fingertip_poses(a)
    assert poses.shape == (50, 5, 4, 4)
    r = poses[..., :3, :3]
    assert np.allclose(r @ np.swapaxes(r, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(r), 1.0)


def test_the_model_is_a_larger_hand_than_the_robot() -> None:
    exo, robot = load_exo(), load_hand()
    straight_h = exo.fingertips(np.zeros(22))
    straight_r = robot.tips(np.zeros(22))
    # Index, middle and ring reach further out than the Sharpa Wave's.
    assert np.all(straight_h[1:4, 2] > straight_r[1:4, 2] + 0.005)


def test_bad_descriptions_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(ExoModelError, match="file not found"):
        load_exo(tmp_path / "none.toml")
    text = DEFAULT_EXO.read_text()
    (tmp_path / "order.toml").write_text(text.replace('name = "ring"', 'name = "ringo"'))
    with pytest.raises(ExoModelError, match="expected"):
        load_exo(tmp_path / "order.toml")
    (tmp_path / "enc.toml").write_text(text.replace("encoder = 21", "encoder = 22"))
    with pytest.raises(ExoModelError, match="encoder must be an index"):
        load_exo(tmp_path / "enc.toml")
    (tmp_path / "dup.toml").write_text(text.replace("encoder = 21", "encoder = 20"))
    with pytest.raises(ExoModelError, match="two joints"):
        load_exo(tmp_path / "dup.toml")
