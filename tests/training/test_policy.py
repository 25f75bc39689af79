"""The policy runner: decoding and anchoring maths, robot statistics, seeded sampling, and a
closed loop of a tiny policy with the simulated robot (MuJoCo)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from uvta.hand import JOINT_LOWER, JOINT_UPPER
from uvta.sim.mujoco_controller import Q_OPEN, start_episode
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import Layout
from uvta.training.cache import square_rgb
from uvta.training.checkpoint import save_checkpoint
from uvta.training.config import RunConfig, load_config
from uvta.training.model import UVTAPolicy
from uvta.training.normalizer import Normalizer, Range
from uvta.training.policy import Observation, PolicyError, PolicyRunner, RunnerOptions, run_rollout

TINY = load_config("tiny")


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def stats(joint_low: float, joint_high: float, move: float) -> dict[str, Range]:
    """Min-max ranges of one embodiment: wrist translation +-move, joints in [low, high]."""
    low = np.r_[[-move] * 3, [-1.0] * 6, [joint_low] * 22]
    high = np.r_[[move] * 3, [1.0] * 6, [joint_high] * 22]
    return {
        "action": Range(low, high),
        "tactile": Range(np.zeros(20), np.full(20, 40.0)),
        "proprio": Range(np.full(22, joint_low), np.full(22, joint_high)),
    }


NORMALIZER = Normalizer({"human": stats(0.0, 0.1, 0.5), "robot": stats(0.2, 1.4, 0.04)})


def runner(config: RunConfig = TINY, normalizer: Normalizer = NORMALIZER) -> PolicyRunner:
    torch.manual_seed(0)
    return PolicyRunner(UVTAPolicy(config.model), normalizer, config, RunnerOptions(device="cpu"))


def live_pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.eye(4)
    t[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    t[:3, 3] = rng.uniform(-0.5, 0.5, 3)
    return t


def gram_schmidt_qr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation from two 3-vectors by QR (an independent route to Gram-Schmidt)."""
    q, r = np.linalg.qr(np.stack([a, b], axis=1))
    q = q * np.sign(np.diag(r))[None, :]
    return np.stack([q[:, 0], q[:, 1], np.cross(q[:, 0], q[:, 1])], axis=1)


def test_anchoring_composes_relative_targets_with_the_live_pose() -> None:
    r = runner()
    rng = np.random.default_rng(1)
    h = TINY.model.horizon
    rel = Rotation.random(h, random_state=2).as_matrix()
    trans = rng.uniform(-0.04, 0.04, (h, 3))
    joints = rng.uniform(0.2, 1.4, (h, 22))
    raw = np.concatenate([trans, rel[:, :, 0], rel[:, :, 1], joints], axis=1)
    live = live_pose(3)
    chunk = r.decode(torch.from_numpy(NORMALIZER.normalize("robot", "action", raw)), live)
    expected = np.empty((h, 4, 4))
    for k in range(h):
        d = np.eye(4)
        d[:3, :3], d[:3, 3] = rel[k], trans[k]
        expected[k] = live @ d
    assert chunk.wrist_targets.shape == (h, 4, 4) and chunk.joint_targets.shape == (h, 22)
    np.testing.assert_allclose(chunk.wrist_targets, expected, atol=1e-6)
    np.testing.assert_allclose(chunk.joint_targets, joints, atol=1e-6)

    # A 6-D rotation off SO(3) (as a sampled one is) is orthonormalised, then composed.
    d6 = rng.normal(size=(h, 6))
    chunk = r.decode(torch.from_numpy(np.c_[np.zeros((h, 3)), d6, np.zeros((h, 22))]), live)
    for k in range(h):
        rot = chunk.wrist_targets[k, :3, :3]
        np.testing.assert_allclose(rot, live[:3, :3] @ gram_schmidt_qr(d6[k, :3], d6[k, 3:]),
                                   atol=1e-6)  # fmt: skip
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-9)
        assert np.linalg.det(rot) == pytest.approx(1.0)


def test_decodes_with_robot_statistics_not_human() -> None:
    r = runner()
    h = TINY.model.horizon
    identity6 = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])  # the 6-D rotation is not scaled
    mid, top = torch.zeros(h, 31), torch.ones(h, 31)
    mid[:, 3:9] = top[:, 3:9] = identity6
    mid = r.decode(mid, np.eye(4))
    np.testing.assert_allclose(mid.joint_targets, 0.8, atol=1e-6)  # robot [0.2, 1.4]; human 0.05
    np.testing.assert_allclose(mid.wrist_targets, np.tile(np.eye(4), (h, 1, 1)), atol=1e-6)
    top = r.decode(top, np.eye(4))
    np.testing.assert_allclose(top.joint_targets, 1.4, atol=1e-6)
    np.testing.assert_allclose(top.wrist_relative[:, :3], 0.04, atol=1e-6)  # human: 0.5
    np.testing.assert_allclose(top.wrist_targets[:, :3, 3], 0.04, atol=1e-6)


def test_tactile_baseline_per_rollout_and_proprio() -> None:
    cfg = RunConfig(dataclasses.replace(TINY.model, use_proprio=True), TINY.train)
    r = runner(cfg)
    rng = np.random.default_rng(0)
    bgr = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    base = rng.uniform(5.0, 9.0, 20).astype(np.float32)
    q = np.full(22, 0.5, np.float32)
    first = r.model_inputs(Observation(bgr, base, np.eye(4), q))
    assert torch.equal(first["image"][0], torch.from_numpy(square_rgb(bgr, 64)))
    np.testing.assert_allclose(first["tactile"][0], NORMALIZER.normalize("robot", "tactile",
                               np.zeros(20)))  # fmt: skip
    later = r.model_inputs(Observation(bgr, base + 10.0, np.eye(4), q))
    np.testing.assert_allclose(later["tactile"][0], 0.5 * np.ones(20) - 1.0, atol=1e-6)
    np.testing.assert_allclose(later["proprio"][0], (0.5 - 0.8) / 0.6, atol=1e-6)
    r.reset()
    again = r.model_inputs(Observation(bgr, base + 10.0, np.eye(4), q))
    np.testing.assert_allclose(again["tactile"][0], first["tactile"][0])
    with pytest.raises(PolicyError, match="use_proprio"):
        r.model_inputs(Observation(bgr, base, np.eye(4)))


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory: pytest.TempPathFactory, train_tiny_policy) -> Path:
    """A tiny policy trained for a few steps on a simulated robot episode, saved and ready."""
    return train_tiny_policy(tmp_path_factory.mktemp("policy"))


def sim_robot(seed: int = 0) -> SimRobot:
    """The MuJoCo robot at the start of a rollout in the scene of `seed`."""
    robot = SimRobot()
    layout = Layout.sample(seed)
    start_episode(robot, layout)
    return robot


def test_sampling_is_deterministic_given_a_seed(policy_dir: Path) -> None:
    obs = sim_robot().observe()
    a = PolicyRunner.load(policy_dir, RunnerOptions(seed=3, device="cpu"))
    b = PolicyRunner.load(policy_dir, RunnerOptions(seed=3, device="cpu"))
    first, twin = a.act(obs), b.act(obs)
    np.testing.assert_array_equal(first.normalized, twin.normalized)
    np.testing.assert_array_equal(first.wrist_targets, twin.wrist_targets)
    assert not np.array_equal(first.normalized, a.act(obs).normalized)  # the stream moves on
    a.reset(seed=3)
    np.testing.assert_array_equal(first.normalized, a.act(obs).normalized)
    other = PolicyRunner.load(policy_dir, RunnerOptions(seed=4, device="cpu"))
    assert not np.array_equal(first.normalized, other.act(obs).normalized)


def test_closed_loop_with_the_simulated_robot(policy_dir: Path) -> None:
    runner = PolicyRunner.load(policy_dir, RunnerOptions(device="cpu"))
    robot_stats = runner.normalizer.stats["robot"]["action"]
    robot = sim_robot()
    plans = run_rollout(runner, robot, steps=3)
    assert len(robot.log.steps) == 1 + 24  # the start, then 8 executed waypoints per plan
    assert robot.sim.time == pytest.approx(24 / 30)
    low, high = robot_stats.low[9:], robot_stats.high[9:]
    moved = high - low > 1e-6  # joints the demonstration never moved keep a unit range
    for chunk in plans:
        q = chunk.joint_targets
        assert q.shape == (16, 22) and np.isfinite(q).all()
        qm = q[:, moved]
        assert (qm >= low[moved] - 1e-5).all() and (qm <= high[moved] + 1e-5).all()
        rot = chunk.wrist_targets[:, :3, :3]
        np.testing.assert_allclose(rot.transpose(0, 2, 1) @ rot, np.tile(np.eye(3), (16, 1, 1)),
                                   atol=1e-9)  # fmt: skip
    # Each plan is anchored where the robot stood when it observed.
    start = robot.log.steps[8].wrist
    step = np.linalg.norm(plans[1].wrist_targets[:, :3, 3] - start[:3, 3], axis=1)
    high = np.maximum(-robot_stats.low[:3], robot_stats.high[:3])
    assert step.max() <= np.linalg.norm(high) + 1e-6
    # The log pairs the state each plan observed with the plan's first waypoint, issued then.
    np.testing.assert_allclose(robot.log.steps[8].wrist_command, plans[1].wrist_targets[0])
    np.testing.assert_allclose(robot.log.steps[15].joint_command, plans[1].joint_targets[7])


def test_simulated_robot_follows_waypoints() -> None:
    robot = sim_robot()
    start = robot.last.wrist.copy()
    target = start.copy()
    target[:3, 3] += [0.03, 0.0, 0.0]
    q = np.clip(Q_OPEN + 0.2, JOINT_LOWER, JOINT_UPPER)
    robot.execute(target[None], q[None])
    moved = robot.last.wrist[0, 3] - start[0, 3]
    assert 0.0 < moved < 0.03  # the arm's soft tracking: part of the way in one period
    robot.execute(np.repeat(target[None], 15, 0), np.repeat(q[None], 15, 0))
    np.testing.assert_allclose(robot.last.wrist[:3, 3], target[:3, 3], atol=2e-3)
    np.testing.assert_allclose(robot.last.joints, q, atol=0.05)
    obs = robot.observe()
    assert obs.image.shape == (480, 640, 3) and obs.tactile.shape == (20,)
    np.testing.assert_allclose(obs.wrist_pose, robot.last.wrist)


def test_a_policy_without_robot_statistics_is_refused(tmp_path: Path) -> None:
    human_only = Normalizer({"human": NORMALIZER.stats["human"]})
    state = UVTAPolicy(TINY.model).state_dict()
    folder = save_checkpoint(tmp_path / "policy", TINY, human_only, {}, state)
    with pytest.raises(PolicyError, match="no robot statistics") as info:
        PolicyRunner.load(folder)
    assert "\n" not in str(info.value)
