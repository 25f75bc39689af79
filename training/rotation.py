"""Wrist targets in the unified action space: relative poses and the continuous 6-D rotation.

A wrist target is expressed in the current wrist frame, dT = T_t^-1 T_target, and written as
its translation (3) and the first two columns of its rotation matrix (6, column 0 then
column 1; Zhou et al.'s continuous representation). Back to SO(3) by Gram-Schmidt. Works on
numpy arrays and torch tensors alike (the policy runner decodes on the model's device).
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch

Array = TypeVar("Array", np.ndarray, torch.Tensor)


def matrix_to_rot6d(r: Array) -> Array:
    """(..., 3, 3) rotation matrices -> (..., 6): first column, then second column."""
    cols = r[..., :, :2]  # (..., 3, 2)
    if isinstance(cols, torch.Tensor):
        return cols.transpose(-1, -2).reshape(*r.shape[:-2], 6)
    return np.swapaxes(cols, -1, -2).reshape(*r.shape[:-2], 6)


def rot6d_to_matrix(d6: Array) -> Array:
    """(..., 6) -> (..., 3, 3) rotation matrices (Gram-Schmidt on the two columns)."""
    if isinstance(d6, torch.Tensor):
        a, b = d6[..., :3], d6[..., 3:6]
        x = torch.nn.functional.normalize(a, dim=-1)
        b = b - (x * b).sum(-1, keepdim=True) * x
        y = torch.nn.functional.normalize(b, dim=-1)
        z = torch.cross(x, y, dim=-1)
        return torch.stack([x, y, z], dim=-1)
    a, b = d6[..., :3], d6[..., 3:6]
    x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - (x * b).sum(-1, keepdims=True) * x
    y = b / np.linalg.norm(b, axis=-1, keepdims=True)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=-1)


def relative_targets(current: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(4, 4) current wrist pose and (K, 4, 4) targets -> (K, 9): translation + 6-D rotation
    of each target in the current wrist frame."""
    rel = np.linalg.solve(current[None], targets)  # current^-1 @ target, batched
    return np.concatenate([rel[:, :3, 3], matrix_to_rot6d(rel[:, :3, :3])], axis=-1)


def anchor_targets(live: Array, wrist9: Array) -> Array:
    """Live wrist pose (..., 4, 4) and relative targets (..., K, 9) -> absolute (..., K, 4, 4):
    T_{t+k} = T_t dT_{t,k}."""
    rot = rot6d_to_matrix(wrist9[..., 3:9])
    if isinstance(wrist9, torch.Tensor):
        rel = torch.zeros(*wrist9.shape[:-1], 4, 4, dtype=wrist9.dtype, device=wrist9.device)
    else:
        rel = np.zeros((*wrist9.shape[:-1], 4, 4), dtype=wrist9.dtype)
    rel[..., :3, :3] = rot
    rel[..., :3, 3] = wrist9[..., :3]
    rel[..., 3, 3] = 1.0
    return live[..., None, :, :] @ rel


__all__ = ["anchor_targets", "matrix_to_rot6d", "relative_targets", "rot6d_to_matrix"]
