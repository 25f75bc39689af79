"""The project's Sharpa Wave model: same kinematics as the vendor's, in every FK we use."""

from pathlib import Path

import numpy as np
import pytest

from uvta.hand import JOINT_LOWER, JOINT_NAMES, JOINT_UPPER
from uvta.ik.hand import DEFAULT_URDF, HandModel, HandModelError, load_hand
from uvta.ik.symbolic import fk_function

torch = pytest.importorskip("torch", reason="pytorch-kinematics needs torch")


def random_q(model: HandModel, n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(model.lower, model.upper, (n, 22))


def torch_fk(model: HandModel, q: np.ndarray) -> np.ndarray:
    """Fingertip poses (N, 5, 4, 4) from pytorch-kinematics (float32 chain)."""
    chain = model.torch_chain()
    assert chain.get_joint_parameter_names() == model.torch_joint_order()
    out = chain.forward_kinematics(torch.tensor(q, dtype=torch.float32))
    return np.stack(
        [out[name].get_matrix().double().numpy() for name in model.torch_tip_frames()], axis=1
    )


def test_project_model_matches_the_vendor_urdf(reference_urdf: Path) -> None:
    ours, vendor = load_hand(), load_hand(reference_urdf)
    assert ours.joint_names == vendor.joint_names == JOINT_NAMES
    assert np.array_equal(ours.lower, vendor.lower)
    assert np.array_equal(ours.upper, vendor.upper)
    q = random_q(ours, 500)
    a, b = torch_fk(ours, q), torch_fk(vendor, q)
    assert np.abs(a[..., :3, 3] - b[..., :3, 3]).max() <= 1e-6  # metres
    assert np.abs(a[..., :3, :3] - b[..., :3, :3]).max() <= 1e-6
    assert np.abs(ours.fk(q) - vendor.fk(q)).max() <= 1e-12  # float64: the same numbers


def test_numpy_fk_matches_pytorch_kinematics() -> None:
    model = load_hand()
    q = random_q(model, 300, seed=1)
    assert np.abs(model.fk(q) - torch_fk(model, q)).max() <= 1e-6


def test_casadi_fk_matches_pytorch_kinematics() -> None:
    model = load_hand()
    fk = fk_function(model)
    q = random_q(model, 100, seed=2)
    ref = torch_fk(model, q)
    for k in range(len(q)):
        tips, dirs = (np.asarray(v).T for v in fk(q[k]))
        assert np.abs(tips - ref[k, :, :3, 3]).max() <= 1e-6
        assert np.abs(dirs - ref[k, :, :3, 2]).max() <= 1e-6


def test_joint_order_limits_and_palm_frame() -> None:
    model = load_hand()
    assert model.joint_names == JOINT_NAMES
    assert np.abs(model.lower - JOINT_LOWER).max() < 1e-4
    assert np.abs(model.upper - JOINT_UPPER).max() < 1e-4
    straight = model.fk(np.zeros(22))
    # Palm frame: the four fingers point along +z, and flexion curls them palmar (+x).
    assert np.allclose(straight[1:, :3, 2], [0.0, 0.0, 1.0], atol=1e-4)
    bent = model.tips(np.where(np.char.endswith(JOINT_NAMES, "MCP_FE"), 0.5, 0.0))
    assert np.all(bent[1:, 0] > straight[1:, 0, 3] + 0.02)


def test_unusable_urdfs_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(HandModelError, match="file not found"):
        load_hand(tmp_path / "missing.urdf")
    text = DEFAULT_URDF.read_text()
    broken = tmp_path / "no_dip.urdf"
    broken.write_text(text.replace('name="right_ring_DIP"', 'name="right_ring_XIP"'))
    with pytest.raises(HandModelError, match="right_ring_DIP"):
        load_hand(broken)
    (tmp_path / "bad.urdf").write_text("<robot><joint")
    with pytest.raises(HandModelError, match="cannot read"):
        load_hand(tmp_path / "bad.urdf")
