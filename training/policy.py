"""Deployment: the UVTA policy in a receding-horizon loop (paper, Section IV-D and Appendix C).

`PolicyRunner` loads a checkpoint or policy folder (EMA weights, the robot's normalisation
statistics) and turns one observation (wrist image, tactile token, live wrist pose, joint
state with `use_proprio`) into an `ActionChunk`: a 16-step chunk sampled with 16 DDIM steps,
decoded with the robot statistics, its 6-D rotations mapped back to SO(3) and its wrist
targets anchored to the live pose, T_{t+k} = T_t dT_{t,k}; finger targets are absolute
joints. `run_rollout` hands the first `execute_steps` (8) waypoints of each chunk to a
`Controller` and replans from the next observation. The tactile head is never used here.
A simulated robot (uvta.sim.mujoco_robot) closes the loop without hardware.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from uvta.training.cache import square_rgb
from uvta.training.checkpoint import load_checkpoint
from uvta.training.config import RunConfig
from uvta.training.frames import JOINT_DIM, TACTILE_DIM, WRIST_DIM
from uvta.training.model import UVTAPolicy
from uvta.training.normalizer import Normalizer
from uvta.training.privileged import STATE_DIM
from uvta.training.rotation import anchor_targets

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
    #: (12,) privileged state of a simulated scene (uvta.training.privileged); needed by a
    #: privileged-state policy only, which no real robot can feed.
    state: np.ndarray | None = None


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
    need += ["state"] if config.model.vision_encoder == "state" else []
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
        m = config.model
        if m.obs_steps > 1 and self.options.execute_steps != m.obs_stride:
            raise PolicyError(
                f"this policy sees {m.obs_steps} observations {m.obs_stride} frames apart, the "
                f"observations of its last updates: execute {m.obs_stride} steps per plan, not "
                f"{self.options.execute_steps}"
            )
        check_robot_statistics(normalizer, config, config.source)
        self.config = config
        # The model inputs of the last obs_steps updates, oldest first (a history policy's).
        self.history: list[dict[str, torch.Tensor]] = []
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
        """Start a new rollout: the next observation's tactile token becomes the baseline
        (and, with a history, stands in for the observations before it)."""
        self.baseline = None
        self.history = []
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
        if cfg.vision_encoder == "state":
            if obs.state is None:
                raise PolicyError("this policy conditions on a simulated scene's privileged "
                                  "state, which this robot does not give")  # fmt: skip
            s = np.asarray(obs.state, np.float32).reshape(STATE_DIM)
            out["state"] = torch.from_numpy(self.normalizer.normalize(ROBOT, "state", s))[None]
        return {k: v.to(self.device) for k, v in out.items()}

    def sample(self, obs: Observation) -> torch.Tensor:
        """The normalised chunk (horizon, 31) for one observation (16 DDIM steps)."""
        x = self.model_inputs(obs)
        n = self.config.model.obs_steps
        if n > 1:  # this update's inputs join the last ones', as the dataset serves them
            self.history = [*(self.history or [x] * n)[1:], x]
            x = {k: torch.stack([h[k] for h in self.history], dim=1) for k in x}
        chunk = self.model.sample(x["image"], x["tactile"], x.get("proprio"), self.generator,
                                  state=x.get("state"))  # fmt: skip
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


__all__ = ["ROBOT", "ActionChunk", "Controller", "Observation", "PolicyError", "PolicyRunner",
           "RunnerOptions", "check_robot_statistics",
           "run_rollout"]  # fmt: skip
