"""One episode's streams -> training frames at 30 Hz: observation, 31-D action chunk, touch.

Every stream is resampled onto one grid on the estimated capture-time axis: the image by the
nearest frame (its offset is kept), touch and joints by linear interpolation, the wrist by
linear interpolation of the position and slerp of the rotation. Where any stream falls
silent for longer than `max_gap_s` the grid is cut; each remaining span is used on its own
so no chunk straddles a gap, and spans shorter than a chunk are dropped (and reported).

Action at frame t (paper, Section IV-B): the wrist target relative to the wrist at the chunk's
first frame (translation + 6-D rotation) and 22 absolute joints. Human targets are the next
motion-capture state (the state at t+1 is the target of step t); robot targets are the
recorded commands. The tactile target is the next `horizon` tokens. Steps past the end of a
span repeat the last real value and are masked out.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from uvta.training.rotation import relative_targets
from uvta.training.streams import HUMAN, EpisodeStreams, Stream

ACTION_DIM, WRIST_DIM, TACTILE_DIM, JOINT_DIM = 31, 9, 20, 22


@dataclass(frozen=True)
class FrameConfig:
    """How episodes become frames."""

    rate_hz: float = 30.0
    horizon: int = 16  # steps per action chunk and tactile target
    max_gap_s: float = 0.1  # a stream silent this long cuts the episode there
    human_baseline_frames: int = 5  # tactile baseline: mean of the first N frames (human)
    robot_baseline_frames: int = 1  # ... and of the first frame (robot)


@dataclass
class Span:
    """Consecutive grid frames of one episode with every stream present."""

    times_ns: np.ndarray  # (T,)
    image_index: np.ndarray  # (T,) index into EpisodeStreams.images
    image_offset_ns: np.ndarray  # (T,) image capture time - frame time
    tactile: np.ndarray  # (T, 20) baseline-corrected token
    joints: np.ndarray  # (T, 22) measured joints (proprioception)
    action: np.ndarray  # (T, H, 31) chunk starting at each frame
    action_mask: np.ndarray  # (T, H) True where the step is real
    tactile_target: np.ndarray  # (T, H, 20) tokens t+1 .. t+H
    tactile_mask: np.ndarray  # (T, H)
    wrist: np.ndarray  # (T, 4, 4) measured wrist pose (world)


@dataclass
class EpisodeFrames:
    """An episode's usable spans and what was cut from it."""

    embodiment: str
    spans: list[Span]
    baseline: np.ndarray  # (20,) subtracted from every tactile token
    notes: list[str] = field(default_factory=list)

    @property
    def frames(self) -> int:
        """Frames kept over all spans."""
        return sum(len(s.times_ns) for s in self.spans)


def interpolate(stream: Stream, grid_ns: np.ndarray) -> np.ndarray:
    """Linear interpolation of (N, ...) values at grid times (clamped at the ends)."""
    t = stream.times_ns
    i = np.clip(np.searchsorted(t, grid_ns, side="right") - 1, 0, len(t) - 2)
    span = (t[i + 1] - t[i]).astype(np.float64)
    w = np.clip((grid_ns - t[i]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    w = w.reshape(-1, *([1] * (stream.values.ndim - 1)))
    v = stream.values
    return (v[i] * (1.0 - w) + v[i + 1] * w).astype(v.dtype, copy=False)


def interpolate_poses(stream: Stream, grid_ns: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses at grid times: linear position, slerp rotation."""
    t = stream.times_ns
    g = np.clip(grid_ns, t[0], t[-1])
    keep = np.r_[True, np.diff(t) > 0]  # Slerp needs strictly increasing times
    slerp = Slerp((t[keep] - t[0]) / 1e9, Rotation.from_matrix(stream.values[keep, :3, :3]))
    out = np.tile(np.eye(4), (len(g), 1, 1))
    out[:, :3, :3] = slerp((g - t[0]) / 1e9).as_matrix()
    out[:, :3, 3] = interpolate(Stream(t, stream.values[:, :3, 3]), g)
    return out


def _nearest(times: np.ndarray, grid: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(times, grid), 1, len(times) - 1)
    return np.where(np.abs(times[i - 1] - grid) <= np.abs(times[i] - grid), i - 1, i)


def _covered(times: np.ndarray, grid: np.ndarray, max_gap_ns: int) -> np.ndarray:
    """Grid points inside the stream's span and not inside a gap longer than max_gap."""
    ok = (grid >= times[0]) & (grid <= times[-1])
    i = np.clip(np.searchsorted(times, grid, side="right") - 1, 0, len(times) - 2)
    return ok & ((times[i + 1] - times[i]) <= max_gap_ns)


def _chunks(values: np.ndarray, n_valid: int, horizon: int, shift: int) -> tuple:
    """For every start t: values[t+shift .. t+shift+H-1] padded with the last valid one."""
    t = np.arange(len(values))[:, None] + shift + np.arange(horizon)[None, :]
    mask = t < n_valid
    return values[np.minimum(t, n_valid - 1)], mask


def episode_frames(streams: EpisodeStreams, config: FrameConfig) -> EpisodeFrames:
    """Resample one episode onto the frame grid and build its chunks."""
    s, h = streams, config.horizon
    named = {"image": s.image_times_ns, "tactile": s.tactile.times_ns,
             "wrist": s.wrist.times_ns, "joints": s.joints.times_ns}  # fmt: skip
    if s.wrist_command is not None and s.joints_command is not None:
        named |= {"wrist command": s.wrist_command.times_ns,
                  "joint command": s.joints_command.times_ns}  # fmt: skip
    start = max(int(t[0]) for t in named.values())
    end = min(int(t[-1]) for t in named.values())
    step_ns = 1e9 / config.rate_hz
    notes: list[str] = []
    if end <= start:
        return EpisodeFrames(s.embodiment, [], np.zeros(TACTILE_DIM), ["streams never overlap"])
    grid = start + np.round(np.arange(int((end - start) / step_ns) + 1) * step_ns).astype(np.int64)
    ok = np.ones(len(grid), bool)
    max_gap = int(config.max_gap_s * 1e9)
    for name, times in named.items():
        cov = _covered(times, grid, max_gap)
        if not cov.all():
            notes.append(f"{name} silent longer than {config.max_gap_s:g} s: "
                         f"{(~cov).sum() / config.rate_hz:.2f} s cut")  # fmt: skip
        ok &= cov
    tactile_all = interpolate(s.tactile, grid).astype(np.float32)
    n_base = config.human_baseline_frames if s.embodiment == HUMAN else config.robot_baseline_frames
    first_ok = np.flatnonzero(ok)[:n_base]
    baseline = tactile_all[first_ok].mean(0) if len(first_ok) else np.zeros(TACTILE_DIM)
    spans = []
    edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(np.int8), 0]))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        need = h + 1 if s.embodiment == HUMAN else h
        if b - a < need:
            notes.append(f"{(b - a) / config.rate_hz:.2f} s span shorter than one chunk dropped")
            continue
        spans.append(_span(s, grid[a:b], tactile_all[a:b] - baseline, h))
    return EpisodeFrames(s.embodiment, spans, baseline.astype(np.float32), notes)


def _span(s: EpisodeStreams, grid: np.ndarray, tactile: np.ndarray, h: int) -> Span:
    image_index = _nearest(s.image_times_ns, grid)
    wrist = interpolate_poses(s.wrist, grid)
    joints = interpolate(s.joints, grid).astype(np.float32)
    if s.embodiment == HUMAN:  # the next state is the target of each step
        target_pose, target_q, shift = wrist, joints, 1
    else:  # the command recorded at each step is its target
        assert s.wrist_command is not None and s.joints_command is not None
        target_pose = interpolate_poses(s.wrist_command, grid)
        target_q = interpolate(s.joints_command, grid).astype(np.float32)
        shift = 0
    idx, mask = _chunks(np.arange(len(grid)), len(grid), h, shift)
    action = np.empty((len(grid), h, ACTION_DIM), np.float32)
    for t in range(len(grid)):
        action[t, :, :WRIST_DIM] = relative_targets(wrist[t], target_pose[idx[t]])
    action[:, :, WRIST_DIM:] = target_q[idx]
    tac_target, tac_mask = _chunks(tactile, len(grid), h, 1)
    return Span(
        times_ns=grid,
        image_index=image_index,
        image_offset_ns=s.image_times_ns[image_index] - grid,
        tactile=tactile.astype(np.float32),
        joints=joints,
        action=action,
        action_mask=mask,
        tactile_target=tac_target.astype(np.float32),
        tactile_mask=tac_mask,
        wrist=wrist,
    )


__all__ = ["ACTION_DIM", "JOINT_DIM", "TACTILE_DIM", "WRIST_DIM", "EpisodeFrames",
           "FrameConfig", "Span", "episode_frames", "interpolate", "interpolate_poses"]  # fmt: skip
