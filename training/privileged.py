"""The privileged state: what a simulated scene tells a policy that no camera has to see.

The ladder's first learned rung (tools/bench/ladder.py) trains a policy on this state in place
of the wrist image, so that a failure there is in diffusion, anchoring or execution and not in
perception. The state of a frame is where the cup stood when the episode began and where the
bowl stands, both in the live wrist frame, and the live wrist's orientation in the world (6-D
rotation): 12 values. Only relative quantities: the demonstrator's command depends on where
its goals are from the hand, never on where the hand is on the table, and a state that also
held the world position would let a policy tell 40 demonstrations apart by where they
passed. (Two points and the orientation fix the position all the same.) A simulated robot
episode records its scene (`uvta.scene` metadata: cup and bowl positions on the table),
which is what makes it privileged: a real robot's archive has no such record, and a policy
trained on it cannot be deployed there.

Before the grasp the cup stands where it began; after it, it moves with the hand, whose pose
is given by the state. So the state determines what the scripted demonstrator does, except
what it learns by touch (the fill), which the policy gets from the tactile token as before.
"""

from __future__ import annotations

import json
from collections.abc import Mapping

import numpy as np

from uvta.training.rotation import matrix_to_rot6d

STATE_DIM = 12
CUP_MID_HEIGHT = 0.06  # m: the cup's mid-height on the table (its 12 cm height halved)


def scene_points(scene: Mapping[str, str]) -> tuple[np.ndarray, np.ndarray]:
    """(cup, bowl) world points (3,) from a `uvta.scene` metadata record; ValueError if absent."""
    try:
        cup = np.asarray(json.loads(scene["cup_xy"]), np.float64)
        bowl = np.asarray(json.loads(scene["bowl_xy"]), np.float64)
    except (KeyError, TypeError, ValueError):
        raise ValueError("no scene record (cup_xy, bowl_xy): not a simulated episode") from None
    if cup.shape != (2,) or bowl.shape != (2,):
        raise ValueError(f"scene record: cup_xy {cup.shape}, bowl_xy {bowl.shape}; expected 2 each")
    return table_points(cup, bowl)


def table_points(cup_xy: np.ndarray, bowl_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(cup, bowl) world points (3,): the cup at its mid-height, the bowl on the table."""
    return np.array([*cup_xy, CUP_MID_HEIGHT], float), np.array([*bowl_xy, 0.0], float)


def privileged_state(wrist: np.ndarray, cup: np.ndarray, bowl: np.ndarray) -> np.ndarray:
    """(N, 4, 4) or (4, 4) wrist poses, world cup and bowl points -> (N, 12) or (12,) float32."""
    w = np.asarray(wrist, np.float64)
    single = w.ndim == 2
    w = w.reshape(-1, 4, 4)
    rot, pos = w[:, :3, :3], w[:, :3, 3]
    # A world point p in the wrist frame: R^T (p - t).
    cup_w = np.einsum("nji,nj->ni", rot, cup[None] - pos)
    bowl_w = np.einsum("nji,nj->ni", rot, bowl[None] - pos)
    out = np.concatenate([cup_w, bowl_w, matrix_to_rot6d(rot)], axis=-1).astype(np.float32)
    return out[0] if single else out


__all__ = ["CUP_MID_HEIGHT", "STATE_DIM", "privileged_state", "scene_points", "table_points"]
