"""Deployment: the UVTA policy in a receding-horizon loop (paper, Section IV-D and Appendix C).

`PolicyRunner` loads a checkpoint or policy folder (EMA weights, the robot's normalisation
statistics) and turns one observation (wrist image, tactile token, live wrist pose, joint
state with `use_proprio`) into an `ActionChunk`: a 16-step chunk sampled with 16 DDIM steps,
decoded with the robot statistics, its 6-D rotations mapped back to SO(3) and its wrist
targets anchored to the live pose, T_{t+k} = T_t dT_{t,k}; finger targets are absolute
joints. `run_rollout` hands the first `execute_steps` (8) waypoints of each chunk to a
`Controller` and replans from the next observation. The tactile head is never used here.
`SimulatedController` closes the loop without a robot: a wrist and hand that follow the
waypoints, the scene's wrist camera rendered from their pose, and touch from the scene.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from drivers.fisheye_render import FisheyeIntrinsics, FisheyeRenderer
from drivers.scene import JOINT_LOWER, JOINT_UPPER, Scene, SceneConfig
from drivers.wave_tactile import WaveTactileEmulator
from training.cache import square_rgb
from training.checkpoint import load_checkpoint
from training.config import RunConfig
from training.frames import JOINT_DIM, TACTILE_DIM, WRIST_DIM
from training.model import UVTAPolicy
from training.normalizer import Normalizer
from training.rotation import anchor_targets
from training.vtpm import Vtpm

ROBOT = "robot"


class PolicyError(Exception):
    """A policy that cannot be deployed, or an observation it cannot use; one line."""


@dataclass(frozen=True)
class RunnerOptions:
    """How the runner samples and how much of each chunk is executed before replanning."""

    execute_steps: int = 8  # waypoints handed to the controller per plan (paper: 8 of 16)
    seed: int = 0  # seeds the sampler's torch.Generator
    device: str | None = None  # None: CUDA when available, else CPU


@dataclass(frozen=True)
class Observation:
    """What the robot gives the policy at one policy update."""

    image: np.ndarray  # (H, W, 3) uint8 BGR, as the wrist camera delivers it
    tactile: np.ndarray  # (20,) raw VTPM token (the runner subtracts the rollout's baseline)
    wrist_pose: np.ndarray  # (4, 4) live wrist pose in the robot's world frame
    joints: np.ndarray | None = None  # (22,) measured hand joints; needed with use_proprio


@dataclass(frozen=True)
class ActionChunk:
    """One decoded plan: absolute wrist and joint targets for the next `horizon` steps."""

    wrist_targets: np.ndarray  # (H, 4, 4) absolute wrist poses, T_t dT_{t,k}
    joint_targets: np.ndarray  # (H, 22) absolute joint angles (rad)
    wrist_relative: np.ndarray  # (H, 9) decoded relative targets (translation + 6-D rotation)
    normalized: np.ndarray  # (H, 31) the model's output before decoding


class Controller(Protocol):
    """A robot (or a simulation of one) that the runner drives."""

    def observe(self) -> Observation:
        """The current observation (image, raw tactile token, wrist pose, joints)."""
        ...

    def execute(self, wrist_targets: np.ndarray, joint_targets: np.ndarray) -> None:
        """Move through (N, 4, 4) wrist and (N, 22) joint waypoints at the control rate."""
        ...


def _device(name: str | None) -> torch.device:
    if name is not None:
        return torch.device(name)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def check_robot_statistics(normalizer: Normalizer, config: RunConfig, where: str) -> None:
    """Raise PolicyError unless the normalizer has every robot field the model needs."""
    need = ["action"]
    need += ["tactile"] if config.model.use_tactile_input else []
    need += ["proprio"] if config.model.use_proprio else []
    have = normalizer.stats.get(ROBOT, {})
    missing = [f for f in need if f not in have]
    if missing:
        raise PolicyError(
            f"{where}: no robot statistics for {', '.join(missing)} (trained without robot "
            f"episodes?); the runner decodes actions with the robot's normalisation"
        )


class PolicyRunner:
    """Samples, decodes and anchors robot action chunks from observations."""

    def __init__(
        self,
        model: UVTAPolicy,
        normalizer: Normalizer,
        config: RunConfig,
        options: RunnerOptions | None = None,
    ) -> None:
        self.options = options or RunnerOptions()
        if not 1 <= self.options.execute_steps <= config.model.horizon:
            raise PolicyError(
                f"execute_steps {self.options.execute_steps} must be between 1 and the "
                f"horizon ({config.model.horizon})"
            )
        check_robot_statistics(normalizer, config, config.source)
        self.config = config
        self.normalizer = normalizer
        self.device = _device(self.options.device)
        self.model = model.to(self.device).eval()
        self.generator = torch.Generator(device=self.device).manual_seed(self.options.seed)
        self.baseline: np.ndarray | None = None

    @classmethod
    def load(cls, directory: Path | str, options: RunnerOptions | None = None) -> PolicyRunner:
        """A runner from a checkpoint or policy folder (its EMA weights and robot stats)."""
        ckpt = load_checkpoint(directory, with_training_state=False)
        check_robot_statistics(ckpt.normalizer, ckpt.config, str(ckpt.directory))
        model = UVTAPolicy(ckpt.config.model)
        try:
            model.load_state_dict(ckpt.ema_state)
        except RuntimeError as e:
            why = " ".join(str(e).split())[:300]
            where = ckpt.directory
            raise PolicyError(f"{where}: EMA weights do not fit its config: {why}") from None
        return cls(model, ckpt.normalizer, ckpt.config, options)

    def reset(self, seed: int | None = None) -> None:
        """Start a new rollout: the next observation's tactile token becomes the baseline."""
        self.baseline = None
        if seed is not None:
            self.generator.manual_seed(seed)

    def model_inputs(self, obs: Observation) -> dict[str, torch.Tensor]:
        """The model's batch-of-one inputs (image, tactile, proprio) for an observation."""
        cfg = self.config.model
        if obs.image.ndim != 3 or obs.image.shape[2] != 3 or obs.image.dtype != np.uint8:
            raise PolicyError(f"image must be (H, W, 3) uint8 BGR, got {obs.image.shape} "
                              f"{obs.image.dtype}")  # fmt: skip
        token = np.asarray(obs.tactile, np.float32).reshape(-1)
        if token.shape != (TACTILE_DIM,):
            raise PolicyError(f"tactile token must have {TACTILE_DIM} values, got {token.size}")
        if self.baseline is None:  # the robot recipe baselines on a recording's first frame
            self.baseline = token.copy()
        image = torch.from_numpy(square_rgb(obs.image, cfg.image_size))[None]
        tactile = np.zeros(TACTILE_DIM, np.float32)
        if cfg.use_tactile_input:
            tactile = self.normalizer.normalize(ROBOT, "tactile", token - self.baseline)
        out = {"image": image, "tactile": torch.from_numpy(tactile)[None]}
        if cfg.use_proprio:
            if obs.joints is None:
                raise PolicyError("this policy conditions on the joint state (use_proprio)")
            q = np.asarray(obs.joints, np.float32).reshape(JOINT_DIM)
            out["proprio"] = torch.from_numpy(self.normalizer.normalize(ROBOT, "proprio", q))[None]
        return {k: v.to(self.device) for k, v in out.items()}

    def sample(self, obs: Observation) -> torch.Tensor:
        """The normalised chunk (horizon, 31) for one observation (16 DDIM steps)."""
        x = self.model_inputs(obs)
        chunk = self.model.sample(x["image"], x["tactile"], x.get("proprio"), self.generator)
        return chunk[0]

    def decode(self, normalized: torch.Tensor | np.ndarray, live_pose: np.ndarray) -> ActionChunk:
        """Robot-unnormalise a (horizon, 31) chunk and anchor its wrist targets to live_pose."""
        norm = torch.as_tensor(normalized).detach().to("cpu", torch.float64)
        raw = self.normalizer.unnormalize(ROBOT, "action", norm).numpy()
        wrist9 = raw[:, :WRIST_DIM]
        live = np.asarray(live_pose, np.float64)
        if live.shape != (4, 4):
            raise PolicyError(f"live wrist pose must be 4 x 4, got {live.shape}")
        return ActionChunk(
            wrist_targets=anchor_targets(live, wrist9),
            joint_targets=raw[:, WRIST_DIM:],
            wrist_relative=wrist9,
            normalized=norm.numpy().astype(np.float32),
        )

    def act(self, obs: Observation) -> ActionChunk:
        """Sample and decode one robot action chunk for the current observation."""
        return self.decode(self.sample(obs), obs.wrist_pose)


def run_rollout(runner: PolicyRunner, controller: Controller, steps: int) -> list[ActionChunk]:
    """`steps` policy updates: observe, plan, execute the first execute_steps waypoints."""
    runner.reset()
    n = runner.options.execute_steps
    plans = []
    for _ in range(steps):
        chunk = runner.act(controller.observe())
        controller.execute(chunk.wrist_targets[:n], chunk.joint_targets[:n])
        plans.append(chunk)
    return plans


class _PosedScene:
    """The scene as the renderer sees it, with the robot's own wrist pose and joints.

    FisheyeRenderer draws from scene time only; this stands in for the Scene and answers
    its wrist and joint queries with the simulated robot's state (the cup follows the wrist
    while the scene's phase is carrying it), everything else from the scene."""

    def __init__(self, scene: Scene) -> None:
        self._scene = scene
        self.pose = np.eye(4)
        self.q = np.zeros(JOINT_DIM)

    def __getattr__(self, name: str) -> object:
        return getattr(self._scene, name)

    def wrist_pose(self, t: float) -> np.ndarray:
        """The robot's wrist pose (whatever the time)."""
        return self.pose

    def joints(self, t: float) -> np.ndarray:
        """The robot's joints (whatever the time)."""
        return self.q

    def cup_pose(self, t: float) -> np.ndarray:
        """The cup on the table, or in the robot's hand while the scene carries it."""
        if self._scene.carrying(t):
            return self.pose @ self._scene.cycle(t).wrist_t_cup
        return self._scene.cup_pose(t)


class SimulatedController:
    """A kinematic robot in the scripted robot scene: follows waypoints, renders, feels.

    The wrist and hand move to each waypoint at `rate_hz` (exactly, or with a first-order
    lag of time constant `lag_s`; joints stay within the hand's limits). The wrist camera
    view is rendered from the robot's own pose and joints. Touch is an approximation, not
    contact physics: the scene's contact forces at the nearest scene phase, the time in the
    current scene cycle whose scripted wrist position and joints are closest to the robot's,
    go through WaveTactileEmulator and VTPM to give the raw 20-D token. The scene clock
    advances with every waypoint and picks the cycle (cup full or empty)."""

    def __init__(
        self,
        scene: Scene | None = None,
        start_t: float = 0.0,
        rate_hz: float = 30.0,
        lag_s: float = 0.0,
        width: int = 640,
        height: int = 480,
        seed: int = 0,
    ) -> None:
        self.scene = scene or Scene(SceneConfig(fixed_layout=True))
        self.rate_hz, self.lag_s = rate_hz, lag_s
        self.t = start_t
        self.wrist_pose = self.scene.wrist_pose(start_t)
        self.joints = np.asarray(self.scene.joints(start_t), np.float64)
        self._posed = _PosedScene(self.scene)
        intr = FisheyeIntrinsics.default(width, height)
        self._renderer = FisheyeRenderer(self._posed, intr)  # type: ignore[arg-type]
        self._tactile = WaveTactileEmulator(seed)
        self._vtpm = Vtpm.default()
        self._phases: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.executed: list[int] = []  # waypoints received per execute() call
        self.trajectory: list[tuple[np.ndarray, np.ndarray]] = []  # (pose, joints) per step

    def _cycle_grid(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scene times, wrist positions and joints of the cycle containing t, at rate_hz."""
        cycle_s = self.scene.config.cycle_s
        k = int(t // cycle_s)
        if k not in self._phases:
            times = k * cycle_s + np.arange(0.0, cycle_s, 1.0 / self.rate_hz)
            pos = np.array([self.scene.wrist_pose(s)[:3, 3] for s in times])
            q = np.array([self.scene.joints(s) for s in times])
            self._phases[k] = (times, pos, q)
        return self._phases[k]

    def nearest_scene_time(self) -> float:
        """The scene time of this cycle whose scripted wrist and hand best match the robot's."""
        times, pos, q = self._cycle_grid(self.t)
        d = np.linalg.norm(pos - self.wrist_pose[:3, 3], axis=1) / 0.02
        d = d + np.linalg.norm(q - self.joints, axis=1) / 0.3
        return float(times[int(np.argmin(d))])

    def observe(self) -> Observation:
        """Render the wrist view and compute the raw tactile token for the current state."""
        ts = self.nearest_scene_time()
        self._posed.pose, self._posed.q = self.wrist_pose, self.joints
        image = self._renderer.render(ts)
        token = self._vtpm.taxels(self._tactile.maps(self.scene.contact_force(ts)))
        return Observation(image, token.astype(np.float32), self.wrist_pose.copy(),
                           self.joints.astype(np.float32))  # fmt: skip

    def execute(self, wrist_targets: np.ndarray, joint_targets: np.ndarray) -> None:
        """Move through the waypoints, one per control period."""
        if len(wrist_targets) != len(joint_targets):
            raise ValueError("wrist and joint waypoints differ in number")
        self.executed.append(len(wrist_targets))
        a = 1.0 if self.lag_s <= 0 else 1.0 - float(np.exp(-1.0 / (self.rate_hz * self.lag_s)))
        for pose, q in zip(wrist_targets, joint_targets, strict=True):
            new = np.eye(4)
            new[:3, 3] = self.wrist_pose[:3, 3] + a * (pose[:3, 3] - self.wrist_pose[:3, 3])
            r0 = self.wrist_pose[:3, :3]
            step = Rotation.from_matrix(r0.T @ pose[:3, :3]).as_rotvec() * a
            new[:3, :3] = r0 @ Rotation.from_rotvec(step).as_matrix()
            self.wrist_pose = new
            self.joints = np.clip(self.joints + a * (q - self.joints), JOINT_LOWER, JOINT_UPPER)
            self.t += 1.0 / self.rate_hz
            self.trajectory.append((new.copy(), self.joints.copy()))


__all__ = ["ROBOT", "ActionChunk", "Controller", "Observation", "PolicyError", "PolicyRunner",
           "RunnerOptions", "SimulatedController", "check_robot_statistics",
           "run_rollout"]  # fmt: skip
