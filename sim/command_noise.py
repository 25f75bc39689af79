"""DART-style noise on the executed wrist commands of a recorded demonstration.

A demonstrator that never errs shows a policy nothing to learn a correction from: the
policy's first few millimetres of drift take it where no demonstration went. So while a
demonstration is recorded, the pose the robot executes is pushed off the demonstrator's
command in a few smooth bumps (a raised-cosine shift of up to `max_shift_m` and a turn of up
to `max_yaw_rad` about world z, each over `window_s`), while the episode records the
demonstrator's own command as the action. The demonstrator is closed-loop on the simulator's
state, so the recorded chunks hold the way back to its path from wherever the wrist was
pushed (Laskey et al., DART, 2017).

The bumps fall in the approach and the carry, never while the fingers close, the cup is
weighed or set down, so the touch reading the decision rests on is the one it would be.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class CommandNoise:
    """How the executed commands are perturbed while recording (None of it in evaluation)."""

    max_shift_m: float = 0.025  # per axis, in x, y and z (z at half)
    max_yaw_rad: float = 0.15
    window_s: tuple[float, float] = (0.35, 0.7)  # each bump's length, drawn in this range
    #: Phases (s from the episode start) a bump may fall in, with one bump each: the reach to
    #: the pre-grasp and the first part of the carry or put-back.
    phases: tuple[tuple[float, float], ...] = ((0.05, 1.05), (4.0, 4.9))
    probability: float = 0.8  # chance each phase gets its bump


@dataclass(frozen=True)
class _Bump:
    t0: float
    length: float
    shift: np.ndarray
    yaw: float


class NoiseInjector:
    """The perturbed pose to execute at each time of one demonstration."""

    def __init__(self, noise: CommandNoise, seed: int) -> None:
        rng = np.random.default_rng([seed, 31])
        self.bumps: list[_Bump] = []
        for lo, hi in noise.phases:
            if rng.random() >= noise.probability:
                continue
            length = float(rng.uniform(*noise.window_s))
            t0 = float(rng.uniform(lo, max(lo, hi - length)))
            shift = rng.uniform(-1.0, 1.0, 3) * noise.max_shift_m * np.array([1.0, 1.0, 0.5])
            yaw = float(rng.uniform(-1.0, 1.0) * noise.max_yaw_rad)
            self.bumps.append(_Bump(t0, length, shift, yaw))

    def perturb(self, pose: np.ndarray, t: float) -> np.ndarray:
        """`pose` (4 x 4, world) as executed at time t: shifted and turned about its origin."""
        for b in self.bumps:
            if b.t0 <= t <= b.t0 + b.length:
                s = float(np.sin(np.pi * (t - b.t0) / b.length) ** 2)
                out = pose.copy()
                turn = Rotation.from_rotvec([0.0, 0.0, b.yaw * s]).as_matrix()
                out[:3, :3] = turn @ pose[:3, :3]
                out[:3, 3] = pose[:3, 3] + b.shift * s
                return out
        return pose


__all__ = ["CommandNoise", "NoiseInjector"]
