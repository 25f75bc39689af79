"""Levenberg-Marquardt over fisheye intrinsics and every view's pose, with exact derivatives.

The problem is a small bundle adjustment: 8 intrinsics (fx, fy, cx, cy, k1..k4) shared by
all views, 6 pose parameters per view, and each corner depending on its own view's pose
only. The normal equations are therefore block-arrow shaped; the Schur complement reduces
each step to one 8x8 solve plus one 6x6 solve per view, so a step costs about as much as
evaluating the residuals. Rotations are updated on the left (R <- exp([w]) R), which keeps
the pose derivative simple: d(RX)/dw = -[RX]x.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass
class Bundle:
    """Corners of all views, stacked: view index, board point and measured pixel of each."""

    view: np.ndarray  # (N,) view index of each corner, 0..n_views-1
    obj: np.ndarray  # (N, 3) board points, m
    img: np.ndarray  # (N, 2) measured pixels
    n_views: int
    pad_mask: np.ndarray = field(init=False)  # (n_views, most corners) bool
    pad_index: np.ndarray = field(init=False)  # (n_views, most corners) corner index

    def __post_init__(self) -> None:
        grouped = not np.any(np.diff(self.view) < 0)
        if not grouped or len(np.unique(self.view)) < self.n_views:
            raise ValueError("corners must be grouped by view, every view with corners")
        # each view's corners in one row of a zero-padded (n_views, most corners) table, so
        # that per-view sums of products are one batched matrix product
        starts = np.searchsorted(self.view, np.arange(self.n_views))
        counts = np.bincount(self.view, minlength=self.n_views)
        col = np.arange(counts.max(initial=0))
        self.pad_mask = col[None, :] < counts[:, None]
        self.pad_index = np.where(self.pad_mask, starts[:, None] + col[None, :], 0)

    def per_view_gram(self, J: np.ndarray, e: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-view J^T J (n, P, P) and J^T e (n, P) of Jacobians (N, 2, P) and errors (N, 2)."""
        n, m = self.pad_mask.shape
        Jp = (J[self.pad_index] * self.pad_mask[:, :, None, None]).reshape(n, 2 * m, -1)
        ep = (e[self.pad_index] * self.pad_mask[:, :, None]).reshape(n, 2 * m, 1)
        Jt = Jp.transpose(0, 2, 1)
        return Jt @ Jp, (Jt @ ep)[..., 0]

    @classmethod
    def of(cls, object_points: list[np.ndarray], image_points: list[np.ndarray]) -> Bundle:
        """Stack per-view (N_i, 3) board points and (N_i, 2) pixels."""
        view = np.concatenate([np.full(len(o), i) for i, o in enumerate(object_points)])
        obj = np.concatenate([np.asarray(o, float).reshape(-1, 3) for o in object_points])
        img = np.concatenate([np.asarray(p, float).reshape(-1, 2) for p in image_points])
        return cls(view.astype(int), obj, img, len(object_points))


@dataclass
class State:
    """Intrinsics (fx, fy, cx, cy, k1..k4) and every view's rotation matrix and translation."""

    intr: np.ndarray  # (8,)
    R: np.ndarray  # (n, 3, 3)
    t: np.ndarray  # (n, 3)

    def copy(self) -> State:
        """An independent copy."""
        return State(self.intr.copy(), self.R.copy(), self.t.copy())


def rotation_matrices(rvecs: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) of rotation vectors (n, 3), Rodrigues' formula."""
    rv = np.asarray(rvecs, float).reshape(-1, 3)
    theta = np.linalg.norm(rv, axis=1)
    k = rv / np.maximum(theta, 1e-300)[:, None]
    K = np.zeros((len(rv), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - K.transpose(0, 2, 1)
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def rotation_vectors(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (n, 3) of rotation matrices (n, 3, 3)."""
    return np.array([cv2.Rodrigues(np.ascontiguousarray(r))[0].ravel() for r in R]).reshape(-1, 3)


def project_with_jacobians(
    cam: np.ndarray, intr: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixels (N, 2) of camera-frame points (N, 3), d pixel / d point (N, 2, 3) and
    d pixel / d intrinsics (N, 2, 8), for the Kannala-Brandt model of `cv2.fisheye`."""
    fx, fy, cx, cy = intr[:4]
    k = intr[4:8]
    x, y, z = cam[:, 0], cam[:, 1], cam[:, 2]
    r2 = x * x + y * y
    r = np.sqrt(r2)
    rho2 = r2 + z * z
    theta = np.arctan2(r, z)
    t2 = theta * theta
    poly = 1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))
    theta_d = theta * poly
    dtheta_d = 1.0 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
    on_axis = r < 1e-9  # the limits there: s = 1/z, ds/dr = 0
    rs = np.where(on_axis, 1.0, r)
    s = np.where(on_axis, 1.0 / z, theta_d / rs)
    ds_dr = np.where(on_axis, 0.0, (dtheta_d * z / rho2 * rs - theta_d) / (rs * rs))
    ds_dz = np.where(on_axis, -1.0 / (z * z), -dtheta_d / rho2)
    mx, my = x * s, y * s
    dm = np.empty((len(cam), 2, 3))
    dsx, dsy = ds_dr * x / rs, ds_dr * y / rs
    dm[:, 0, 0] = s + x * dsx
    dm[:, 0, 1] = x * dsy
    dm[:, 0, 2] = x * ds_dz
    dm[:, 1, 0] = y * dsx
    dm[:, 1, 1] = s + y * dsy
    dm[:, 1, 2] = y * ds_dz
    d_cam = dm * np.array([fx, fy])[None, :, None]
    d_intr = np.zeros((len(cam), 2, 8))
    d_intr[:, 0, 0], d_intr[:, 1, 1] = mx, my
    d_intr[:, 0, 2], d_intr[:, 1, 3] = 1.0, 1.0
    powers = theta[:, None] ** np.array([3, 5, 7, 9])[None, :]  # d theta_d / d k_j
    d_intr[:, 0, 4:] = (fx * x / rs)[:, None] * powers
    d_intr[:, 1, 4:] = (fy * y / rs)[:, None] * powers
    px = np.stack([fx * mx + cx, fy * my + cy], axis=1)
    return px, d_cam, d_intr


def residuals(b: Bundle, st: State) -> np.ndarray:
    """Reprojection errors (N, 2), px."""
    cam = np.einsum("nij,nj->ni", st.R[b.view], b.obj) + st.t[b.view]
    px, _, _ = project_with_jacobians(cam, st.intr)
    return px - b.img


def _normal_equations(
    b: Bundle, st: State, w: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cost and the blocks of J^T W J and J^T W e: U (8, 8), V (n, 6, 6), W (n, 8, 6),
    g_a (8,), g_p (n, 6)."""
    p = np.einsum("nij,nj->ni", st.R[b.view], b.obj)
    px, d_cam, d_intr = project_with_jacobians(p + st.t[b.view], st.intr)
    e = (px - b.img) * w[:, None]
    # d pixel / d w = d_cam @ -[p]x, row by row a cross product: p x (row of d_cam)
    d_rot = np.cross(p[:, None, :], d_cam)
    J = np.concatenate([d_intr, d_rot, d_cam], axis=2) * w[:, None, None]
    JtJ, Jte = b.per_view_gram(J, e)
    U = JtJ[:, :8, :8].sum(axis=0)
    return float(np.sum(e * e)), U, JtJ[:, 8:, 8:], JtJ[:, :8, 8:], Jte[:, :8].sum(0), Jte[:, 8:]


def _step(
    U: np.ndarray,
    V: np.ndarray,
    W: np.ndarray,
    g_a: np.ndarray,
    g_p: np.ndarray,
    lam: float,
    fix_intrinsics: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """The damped Gauss-Newton step (intrinsics, poses) by the Schur complement."""
    eye6 = np.eye(6)
    Vd = V + lam * (V * eye6) + 1e-12 * eye6  # Marquardt's scaling, kept invertible
    Vinv = np.linalg.inv(Vd)
    if fix_intrinsics:
        return np.zeros(8), -np.einsum("nij,nj->ni", Vinv, g_p)
    Ud = U + lam * np.diag(np.diag(U)) + 1e-12 * np.eye(8)
    WVinv = W @ Vinv
    S = Ud - np.einsum("nij,nkj->ik", WVinv, W)
    rhs = -g_a + np.einsum("nij,nj->i", WVinv, g_p)
    da = np.linalg.solve(S, rhs)
    dp = -np.einsum("nij,nj->ni", Vinv, g_p + np.einsum("nji,j->ni", W, da))
    return da, dp


def _apply(st: State, da: np.ndarray, dp: np.ndarray) -> State:
    return State(st.intr + da, rotation_matrices(dp[:, :3]) @ st.R, st.t + dp[:, 3:])


def solve(
    b: Bundle,
    start: State,
    weights: np.ndarray | None = None,
    fix_intrinsics: bool = False,
    max_iterations: int = 100,
) -> tuple[State, float]:
    """Minimise sum of (weight * error)^2 over corners; returns the state and that cost."""
    w = np.ones(len(b.view)) if weights is None else np.asarray(weights, float)
    st = start.copy()
    cost, *blocks = _normal_equations(b, st, w)
    lam = 1e-3
    for _ in range(max_iterations):
        da, dp = _step(*blocks, lam, fix_intrinsics)
        trial = _apply(st, da, dp)
        new, *trial_blocks = _normal_equations(b, trial, w)  # steps are mostly taken
        if np.isfinite(new) and new < cost:
            converged = cost - new < 1e-10 * cost + 1e-20  # pixels to ~1e-5 of their noise
            st, lam, cost, blocks = trial, max(lam / 3.0, 1e-9), new, trial_blocks
            if converged:
                break
        else:
            lam *= 8.0
            if lam > 1e10:
                break  # no step lowers the cost: a minimum to working precision
    return st, cost
