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

Each bump belongs to one phase of the demonstrator and is timed from that phase's start, so
it falls where it is meant to whatever the scene's timing. Bumps are large in the reach and
the carry and small (a few mm) in the approach and while the fingers close: a policy that
ends its approach a centimetre off, or lets the wrist sink while it grips, is then in a state
a demonstration went through and came back from. None fall while the cup is weighed, tipped
or set down, so the touch reading the decision rests on is the one it would be.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class BumpWindow:
    """Where one bump may fall: in `phase` (the demonstrator's phase name), starting within
    `start_s` seconds of the phase's start, at `scale` times the full shift and turn."""

    phase: str
    start_s: tuple[float, float]
    scale: float = 1.0


@dataclass(frozen=True)
class CommandNoise:
    """How the executed commands are perturbed while recording (None of it in evaluation)."""

    max_shift_m: float = 0.025  # per axis, in x, y and z (z at half)
    max_yaw_rad: float = 0.15
    window_s: tuple[float, float] = (0.25, 0.5)  # each bump's length, drawn in this range
    #: One bump each, with `probability`: two in the reach, one at the start of the approach
    #: and one while the fingers close (both small: the hand is at the cup), one in the carry.
    #: A bump cut short by its phase's end leaves the wrist where it was pushed, and the
    #: demonstrator goes on from there.
    windows: tuple[BumpWindow, ...] = (
        BumpWindow("reach", (0.0, 0.25)),
        BumpWindow("reach", (0.3, 0.6)),
        BumpWindow("approach", (0.0, 0.1), 0.3),
        BumpWindow("close", (0.0, 0.4), 0.15),
        BumpWindow("carry", (0.0, 0.4)),
    )
    probability: float = 0.9  # chance each window gets its bump


@dataclass(frozen=True)
class _Bump:
    phase: str
    t0: float
    length: float
    shift: np.ndarray
    yaw: float


class NoiseInjector:
    """The perturbed pose to execute at each moment of one demonstration."""

    def __init__(self, noise: CommandNoise, seed: int) -> None:
        rng = np.random.default_rng([seed, 31])
        self.bumps: list[_Bump] = []
        for w in noise.windows:
            if rng.random() >= noise.probability:
                continue
            length = float(rng.uniform(*noise.window_s))
            t0 = float(rng.uniform(*w.start_s))
            size = noise.max_shift_m * w.scale * np.array([1.0, 1.0, 0.5])
            shift = rng.uniform(-1.0, 1.0, 3) * size
            yaw = float(rng.uniform(-1.0, 1.0) * noise.max_yaw_rad * w.scale)
            self.bumps.append(_Bump(w.phase, t0, length, shift, yaw))

    @property
    def phases(self) -> frozenset[str]:
        """The phases some bump falls in."""
        return frozenset(b.phase for b in self.bumps)

    def offset(self, phase: str, t: float) -> tuple[np.ndarray, float]:
        """The shift (m, world) and turn (rad about world z) of `phase`'s bumps at t seconds
        into it (summed where two overlap, so the push stays smooth)."""
        shift, yaw = np.zeros(3), 0.0
        for b in self.bumps:
            if b.phase == phase and b.t0 <= t <= b.t0 + b.length:
                s = float(np.sin(np.pi * (t - b.t0) / b.length) ** 2)
                shift, yaw = shift + b.shift * s, yaw + b.yaw * s
        return shift, yaw

    def nudge(self, pose: np.ndarray, phase: str, t: float, dt: float) -> np.ndarray:
        """`pose` (4 x 4, world) as executed t seconds into `phase`: moved by how much the
        phase's bumps grew since t - dt. The demonstrator commands from the measured pose, so
        these nudges add up to the bump while it rises and take it back as it falls, unless
        the demonstrator has already steered the wrist towards its goal from where it was
        pushed."""
        (s1, y1), (s0, y0) = self.offset(phase, t), self.offset(phase, t - dt)
        out = pose.copy()
        out[:3, :3] = Rotation.from_rotvec([0.0, 0.0, y1 - y0]).as_matrix() @ pose[:3, :3]
        out[:3, 3] = pose[:3, 3] + (s1 - s0)
        return out


__all__ = ["BumpWindow", "CommandNoise", "NoiseInjector"]
