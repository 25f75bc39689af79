"""The unified wrist action: relative poses and the continuous 6-D rotation."""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from uvta.training.rotation import (
    anchor_targets,
    matrix_to_rot6d,
    relative_targets,
    rot6d_to_matrix,
)


def _poses(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    out[:, :3, 3] = rng.uniform(-0.5, 0.5, (n, 3))
    return out


def test_6d_rotation_round_trip_numpy_and_torch() -> None:
    r = Rotation.random(500, random_state=1).as_matrix()
    d6 = matrix_to_rot6d(r)
    assert d6.shape == (500, 6)
    assert np.allclose(d6[:, :3], r[:, :, 0]) and np.allclose(d6[:, 3:], r[:, :, 1])
    assert np.abs(rot6d_to_matrix(d6) - r).max() < 1e-12
    t = torch.from_numpy(r)
    assert torch.allclose(rot6d_to_matrix(matrix_to_rot6d(t)), t, atol=1e-12)


def test_6d_decoding_projects_a_noisy_prediction_onto_so3() -> None:
    d6 = matrix_to_rot6d(Rotation.random(50, random_state=2).as_matrix())
    d6 = d6 + np.random.default_rng(0).normal(0, 0.1, d6.shape)
    m = rot6d_to_matrix(d6)
    assert np.allclose(m @ np.swapaxes(m, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(m), 1.0)


def test_composing_relative_targets_with_the_live_pose_gives_the_absolute_ones() -> None:
    live, targets = _poses(1, 3)[0], _poses(16, 4)
    rel = relative_targets(live, targets)
    assert rel.shape == (16, 9)
    assert np.abs(anchor_targets(live, rel) - targets).max() < 1e-6
    # the same in torch, batched over chunks, as the policy runner decodes
    lives = torch.from_numpy(np.stack([live, live]))
    back = anchor_targets(lives, torch.from_numpy(np.stack([rel, rel])))
    assert (back - torch.from_numpy(targets)).abs().max() < 1e-6
    # and against the direct definition: translation is T_t^-1 applied to the target origin
    expect = np.linalg.inv(live) @ targets[3]
    assert np.allclose(rel[3, :3], expect[:3, 3])
