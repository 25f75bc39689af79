"""What a UVTA training frame becomes in a LeRobot dataset: features, their names, episodes.

The frames are the trainer's own (the processed-episode cache: the same 30 Hz grid,
baseline-corrected touch and action definition). A LeRobot episode is one span of an
archive (a stream falling silent cuts an archive into spans), since LeRobot's time axis
within an episode is frame_index / fps. A frame is kept when its first action step is real
(the trainer's samples): a human span loses its last frame, whose target would be the state
after the span.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uvta.hand import FINGERS, JOINT_NAMES
from uvta.training.cache import CachedEpisode
from uvta.training.dataset import EMBODIMENT_ID
from uvta.training.frames import ACTION_DIM, JOINT_DIM, TACTILE_DIM, WRIST_DIM
from uvta.training.rotation import matrix_to_rot6d
from uvta.training.vtpm import VtpmConfig

VIDEO_KEY = "observation.images.wrist"
STATE, TACTILE, ACTION = "observation.state", "observation.tactile", "action"
EMBODIMENT, CAPTURE_TIME = "embodiment", "capture_time_ns"
# The 6-D rotation is the rotation matrix's first two columns: r<row><column>.
_POSE = ("x", "y", "z", "r00", "r10", "r20", "r01", "r11", "r21")


def state_names() -> list[str]:
    """The 22 measured joints (rad), then the wrist pose in the world (m, 6-D rotation)."""
    return [*JOINT_NAMES, *(f"wrist.{p}" for p in _POSE)]


def action_names() -> list[str]:
    """The wrist target in the current wrist frame (m, 6-D rotation), then 22 joint targets."""
    return [*(f"wrist_delta.{p}" for p in _POSE), *JOINT_NAMES]


def tactile_names(vtpm: VtpmConfig) -> list[str]:
    """finger.region for the 20 taxels, finger-major (thumb..little), glove region order."""
    return [f"{f}.{r.name}" for f in FINGERS for r in vtpm.regions]


def numeric_features(vtpm: VtpmConfig) -> dict[str, dict]:
    """The per-frame numeric features (LeRobot feature dicts), before LeRobot's defaults."""
    names = {STATE: state_names(), TACTILE: tactile_names(vtpm), ACTION: action_names()}
    assert [len(v) for v in names.values()] == [JOINT_DIM + WRIST_DIM, TACTILE_DIM, ACTION_DIM]
    out: dict[str, dict] = {
        k: {"dtype": "float32", "shape": [len(v)], "names": v} for k, v in names.items()
    }
    out[EMBODIMENT] = {"dtype": "int64", "shape": [1], "names": None}
    out[CAPTURE_TIME] = {"dtype": "int64", "shape": [1], "names": None}
    return out


@dataclass
class SpanFrames:
    """One LeRobot episode's frames: a span of one processed archive."""

    span: int  # which span of the archive
    images: np.ndarray  # (T, 3, S, S) uint8 RGB
    values: dict[str, np.ndarray]  # numeric feature -> (T,) or (T, D)


def span_frames(ep: CachedEpisode) -> list[SpanFrames]:
    """The archive's spans as LeRobot episodes (frames with a real first action)."""
    keep = np.asarray(ep["action_mask"])[:, 0]
    span = np.asarray(ep["span"])
    out = []
    for s in np.unique(span):
        idx = np.flatnonzero((span == s) & keep)
        if len(idx) == 0:
            continue
        wrist = np.asarray(ep["wrist"])[idx]
        pose = np.concatenate([wrist[:, :3, 3], matrix_to_rot6d(wrist[:, :3, :3])], axis=1)
        values = {
            STATE: np.concatenate([np.asarray(ep["joints"])[idx], pose], 1).astype(np.float32),
            TACTILE: np.asarray(ep["tactile"])[idx].astype(np.float32),
            ACTION: np.asarray(ep["action"])[idx, 0].astype(np.float32),
            EMBODIMENT: np.full(len(idx), EMBODIMENT_ID[ep.embodiment], np.int64),
            CAPTURE_TIME: np.asarray(ep["times_ns"])[idx].astype(np.int64),
        }
        assert idx[-1] - idx[0] + 1 == len(idx)  # a span's kept frames are consecutive
        images = ep["images"][idx[0] : idx[-1] + 1]  # a view: read while encoding
        out.append(SpanFrames(int(s), images, values))
    return out


__all__ = ["ACTION", "CAPTURE_TIME", "EMBODIMENT", "STATE", "TACTILE", "VIDEO_KEY",
           "SpanFrames", "action_names", "numeric_features", "span_frames", "state_names",
           "tactile_names"]  # fmt: skip
