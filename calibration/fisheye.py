"""The Kannala-Brandt fisheye model in numpy, both ways, as `cv2.fisheye` defines it.

`cv2.fisheye.undistortPoints` returns x/z and so cannot express rays at or beyond 90 degrees
off the axis, which a ~190 degree lens sees; `rays` here returns unit vectors and works to the
edge of the image circle. `project` is vectorised over any number of points and poses, for
least-squares refinements that would otherwise call OpenCV once per view.
"""

from __future__ import annotations

import numpy as np


def distort_theta(theta: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Distorted normalised radius of rays `theta` rad off the axis."""
    t2 = theta * theta
    k1, k2, k3, k4 = (float(d) for d in np.ravel(D)[:4])
    return theta * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))


def project(points_cam: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Pixels (..., 2) of camera-frame points (..., 3); skew-free K."""
    p = np.asarray(points_cam, dtype=np.float64)
    r = np.hypot(p[..., 0], p[..., 1])
    theta = np.arctan2(r, p[..., 2])
    scale = np.where(r > 1e-12, distort_theta(theta, D) / np.maximum(r, 1e-12), 1.0 / p[..., 2])
    u = K[0, 0] * p[..., 0] * scale + K[0, 2]
    v = K[1, 1] * p[..., 1] * scale + K[1, 2]
    return np.stack([u, v], axis=-1)


def rays(pixels: np.ndarray, K: np.ndarray, D: np.ndarray, theta_max: float = 1.75) -> np.ndarray:
    """Unit camera-frame rays (..., 3) of pixels (..., 2); NaN beyond `theta_max` rad."""
    px = np.asarray(pixels, dtype=np.float64)
    x = (px[..., 0] - K[0, 2]) / K[0, 0]
    y = (px[..., 1] - K[1, 2]) / K[1, 1]
    rd = np.hypot(x, y)
    theta = np.array(rd, copy=True)  # exact for an equidistant lens (D = 0)
    # Newton on distort_theta(theta) = rd; converges from theta = rd
    for _ in range(12 if np.any(np.ravel(D)[:4]) else 0):
        t2 = theta * theta
        k1, k2, k3, k4 = (float(d) for d in np.ravel(D)[:4])
        f = distort_theta(theta, D) - rd
        df = 1.0 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
        theta = theta - f / df
    s = np.where(rd > 1e-12, np.sin(theta) / np.maximum(rd, 1e-12), 1.0)
    out = np.stack([x * s, y * s, np.cos(theta)], axis=-1)
    out[(theta > theta_max) | (theta < 0)] = np.nan
    return out


def _rotate(rvecs: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Rotate points (N, 3) by rotation vectors (N, 3), Rodrigues' formula."""
    theta = np.linalg.norm(rvecs, axis=1, keepdims=True)
    k = rvecs / np.maximum(theta, 1e-12)
    c, s = np.cos(theta), np.sin(theta)
    kdp = np.sum(k * points, axis=1, keepdims=True)
    return points * c + np.cross(k, points) * s + k * kdp * (1 - c)


def refine(
    object_points: list[np.ndarray],
    image_points: list[np.ndarray],
    K: np.ndarray,
    D: np.ndarray,
    rvecs: list[np.ndarray],
    tvecs: list[np.ndarray],
    weights: np.ndarray | None = None,
    fix_intrinsics: bool = False,
    max_iterations: int = 100,
) -> tuple[float, np.ndarray, np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """Least-squares refinement of fx, fy, cx, cy, D and every view's pose (pixel residuals).

    The cost of `cv2.fisheye.calibrate` with this module's projection: OpenCV's goes through
    x/z and so folds points beyond 90 degrees off the axis, which this lens sees, back into
    the image. `weights` (one per corner, stacked view by view) scale each corner's error;
    with `fix_intrinsics` only the poses move (PnP). Returns (rms px, K, D, rvecs, tvecs),
    the rms over the corners of nonzero weight.
    """
    from uvta.calibration import bundle

    b = bundle.Bundle.of(object_points, image_points)
    intr = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], np.ravel(D)[:4]].astype(float)
    start = bundle.State(intr, bundle.rotation_matrices(np.array(rvecs)), np.array(tvecs, float))
    st, _ = bundle.solve(b, start, weights, fix_intrinsics, max_iterations)
    err = bundle.residuals(b, st)
    used = np.ones(len(err), bool) if weights is None else np.asarray(weights) > 0
    rms = float(np.sqrt(np.mean(np.sum(err[used] ** 2, axis=1)))) if used.any() else np.nan
    k = np.array([[st.intr[0], 0.0, st.intr[2]], [0.0, st.intr[1], st.intr[3]], [0, 0, 1.0]])
    return rms, k, st.intr[4:].copy(), list(bundle.rotation_vectors(st.R)), list(st.t)


def planar_poses(
    object_points: list[np.ndarray], image_points: list[np.ndarray], K: np.ndarray, D: np.ndarray
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Rough camera_T_target poses: OpenCV's planar PnP (IPPE) on the rays of each view's
    points less than 80 degrees off the axis (identity 0.3 m ahead where that fails)."""
    import cv2

    rvecs, tvecs = [], []
    counts = [len(np.asarray(p).reshape(-1, 2)) for p in image_points]
    all_px = np.concatenate([np.asarray(p, float).reshape(-1, 2) for p in image_points])
    all_rays = np.split(rays(all_px, K, D, theta_max=np.deg2rad(80.0)), np.cumsum(counts)[:-1])
    for o, ray in zip(object_points, all_rays, strict=True):
        obj = np.asarray(o, float).reshape(-1, 3)
        use = np.isfinite(ray[:, 2])
        ok = False
        if use.sum() >= 4:
            plane = ray[use, :2] / ray[use, 2:]
            ok, r, t = cv2.solvePnP(obj[use], plane, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
            ok = ok and bool(np.isfinite(r).all() and np.isfinite(t).all())
        rvecs.append(np.ravel(r) if ok else np.zeros(3))
        tvecs.append(np.ravel(t) if ok else np.array([0.0, 0.0, 0.3]))
    return rvecs, tvecs


def solve_pnp(
    object_points: list[np.ndarray], image_points: list[np.ndarray], K: np.ndarray, D: np.ndarray
) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """camera_T_target poses (rvecs, tvecs) of planar targets in several views, and each rms.

    Each view starts from `planar_poses`; one joint `refine` of all poses (intrinsics fixed)
    then minimises the pixel errors of every point.
    """
    if not object_points:
        return [], [], np.zeros(0)
    rvecs, tvecs = planar_poses(object_points, image_points, K, D)
    _, _, _, rvecs, tvecs = refine(
        object_points, image_points, K, D, rvecs, tvecs, fix_intrinsics=True
    )
    rms = []
    for o, p, r, t in zip(object_points, image_points, rvecs, tvecs, strict=True):
        cam = _rotate(np.tile(r, (len(o), 1)), np.asarray(o, float)) + t
        rms.append(np.sqrt(np.mean(np.sum((project(cam, K, D) - p) ** 2, axis=1))))
    return rvecs, tvecs, np.array(rms)
