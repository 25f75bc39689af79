"""DART-style noise on the executed wrist commands of a recorded demonstration.

A demonstrator that never errs shows a policy nothing to learn a correction from: the
policy's first few millimetres of drift take it where no demonstration went. So while a
demonstration is recorded, the pose the robot executes is pushed off the demonstrator's
command in a few smooth bumps (a raised-cosine shift of up to `max_shift_m` and a turn of up
to `max_yaw_rad` about world z, each over `window_s`), while the episode records the
demonstrator's own command as the action. The demonstrator computes every command from the
measured pose (uvta.sim.mujoco_controller), so the recorded command is its own for the state
the push left, and the chunks hold the way to its goal from wherever the wrist was pushed
(Laskey et al., DART, 2017).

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
    window_s: tuple[float, float] = (0.25, 0.5)  # each bump's length, drawn in this range
    #: Times (s from the episode start) a bump may fall in, one bump each: about when the
    #: demonstrator reaches for the pre-grasp (two) and carries a full cup. Only those phases are
    #: pushed (uvta.sim.mujoco_controller.NOISY_PHASES); a bump cut short by its phase's end
    #: leaves the wrist where it was pushed, and the demonstrator goes on from there.
    phases: tuple[tuple[float, float], ...] = ((0.05, 0.45), (0.4, 0.8), (3.6, 4.3))
    probability: float = 0.9  # chance each phase gets its bump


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

    def offset(self, t: float) -> tuple[np.ndarray, float]:
        """The bumps' shift (m, world) and turn (rad about world z) at time t (summed where
        two overlap, so the push stays smooth)."""
        shift, yaw = np.zeros(3), 0.0
        for b in self.bumps:
            if b.t0 <= t <= b.t0 + b.length:
                s = float(np.sin(np.pi * (t - b.t0) / b.length) ** 2)
                shift, yaw = shift + b.shift * s, yaw + b.yaw * s
        return shift, yaw

    def nudge(self, pose: np.ndarray, t: float, dt: float) -> np.ndarray:
        """`pose` (4 x 4, world) as executed at time t: moved by how much the bumps grew since
        t - dt. The demonstrator commands from the measured pose, so these nudges add up to
        the bump while it rises and take it back as it falls, unless the demonstrator has
        already steered the wrist towards its goal from where it was pushed."""
        (s1, y1), (s0, y0) = self.offset(t), self.offset(t - dt)
        out = pose.copy()
        out[:3, :3] = Rotation.from_rotvec([0.0, 0.0, y1 - y0]).as_matrix() @ pose[:3, :3]
        out[:3, 3] = pose[:3, 3] + (s1 - s0)
        return out


__all__ = ["CommandNoise", "NoiseInjector"]
