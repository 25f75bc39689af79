"""The MuJoCo hand: generated from the project's URDF, it must keep the hand vocabulary's joint
order and limits, the URDF's kinematics (checked with pytorch-kinematics) and the vendor's
actuator gains."""

from __future__ import annotations

import mujoco
import numpy as np
import pytorch_kinematics as pk
import torch

from uvta.hand import FINGERS, JOINT_LOWER, JOINT_NAMES, JOINT_UPPER
from uvta.ik.hand import load_hand
from uvta.sim.mujoco_model import WRIST_T_PALM, tip_site_name
from uvta.sim.mujoco_task import TaskSim


def test_joint_order_and_limits_equal_the_hand_vocabulary() -> None:
    m = TaskSim().model
    hinges = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    assert [m.joint(j).name for j in hinges] == list(JOINT_NAMES)
    # The URDF spells 10 degrees -0.17453293 where the vocabulary rounds it to -0.1745.
    np.testing.assert_allclose(m.jnt_range[hinges, 0], JOINT_LOWER, atol=4e-5)
    np.testing.assert_allclose(m.jnt_range[hinges, 1], JOINT_UPPER, atol=1e-9)
    assert [m.actuator(a).name for a in range(m.nu)] == list(JOINT_NAMES)
    np.testing.assert_allclose(m.actuator_ctrlrange, m.jnt_range[hinges], atol=1e-9)


def test_actuator_gains_are_the_vendor_s() -> None:
    m = TaskSim().model
    # Position gains of the vendor's right_sharpa_wave.xml (N m / rad).
    vendor = {"thumb_CMC_FE": 6.95, "thumb_CMC_AA": 13.2, "thumb_MCP_FE": 4.76,
              "thumb_MCP_AA": 6.62, "thumb_IP": 0.9, "index_MCP_FE": 4.76, "index_PIP": 0.9,
              "ring_DIP": 0.9, "little_CMC": 1.38, "little_MCP_AA": 6.62}  # fmt: skip
    for name, kp in vendor.items():
        assert m.actuator(name).gainprm[0] == kp
        assert m.actuator(name).biasprm[1] == -kp


def test_fingertips_follow_the_urdf_kinematics() -> None:
    """MuJoCo's fingertip sites in the palm frame against pytorch-kinematics on the URDF."""
    sim = TaskSim()
    m, d = sim.model, sim.data
    hand = load_hand()
    chain = pk.build_chain_from_urdf(hand.path.read_bytes()).to(dtype=torch.float64)
    rng = np.random.default_rng(3)
    palm = m.body("palm").id
    for _ in range(3):
        q = rng.uniform(JOINT_LOWER, JOINT_UPPER)
        d.qpos[[m.joint(n).qposadr[0] for n in JOINT_NAMES]] = q
        mujoco.mj_kinematics(m, d)
        palm_t = np.eye(4)
        palm_t[:3, :3], palm_t[:3, 3] = d.xmat[palm].reshape(3, 3), d.xpos[palm]
        order = chain.get_joint_parameter_names()
        theta = torch.tensor([[q[hand.torch_joint_order().index(n)] for n in order]])
        frames = chain.forward_kinematics(theta)
        for f, tip in zip(FINGERS, hand.torch_tip_frames(), strict=True):
            site = m.site(tip_site_name(f)).id
            got = np.eye(4)
            got[:3, :3], got[:3, 3] = d.site_xmat[site].reshape(3, 3), d.site_xpos[site]
            expect = frames[tip].get_matrix()[0].numpy()
            np.testing.assert_allclose(np.linalg.inv(palm_t) @ got, expect, atol=1e-6)
    # The palm hangs under the wrist as WRIST_T_PALM says.
    wrist = m.body("wrist").id
    r = d.xmat[wrist].reshape(3, 3).T @ d.xmat[palm].reshape(3, 3)
    np.testing.assert_allclose(r, WRIST_T_PALM[:3, :3], atol=1e-9)
