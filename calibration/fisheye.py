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
    theta = np.array(rd, copy=True)
    for _ in range(12):  # Newton on distort_theta(theta) = rd; converges from theta = rd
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
    robust_px: float | None = 1.0,
    fix_intrinsics: bool = False,
    max_iterations: int = 100,
) -> tuple[float, np.ndarray, np.ndarray, list[np.ndarray], list[np.ndarray]]:
    """Least-squares refinement of fx, fy, cx, cy, D and every view's pose (pixel residuals).

    The cost of `cv2.fisheye.calibrate` (corners beyond `robust_px` down-weighted; None:
    plain least squares) with this module's projection: OpenCV's goes through x/z and so
    folds points beyond 90 degrees off the axis, which this lens sees, back into the image.
    With `fix_intrinsics` only the poses move (PnP). Returns (rms px, K, D, rvecs, tvecs).
    """
    from scipy.optimize import least_squares

    n = len(object_points)
    view = np.concatenate([np.full(len(o), i) for i, o in enumerate(object_points)])
    obj = np.concatenate([np.asarray(o, float).reshape(-1, 3) for o in object_points])
    img = np.concatenate([np.asarray(p, float).reshape(-1, 2) for p in image_points]).ravel()
    row_view = np.repeat(view, 2)
    intr0 = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], np.ravel(D)[:4]]
    poses0 = np.concatenate(
        [np.r_[np.ravel(r), np.ravel(t)] for r, t in zip(rvecs, tvecs, strict=True)]
    )
    m = 0 if fix_intrinsics else 8

    def split(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        intr = intr0 if fix_intrinsics else x[:8]
        k = np.array([[intr[0], 0.0, intr[2]], [0.0, intr[1], intr[3]], [0.0, 0.0, 1.0]])
        return k, intr[4:8], x[m:].reshape(n, 6)

    def residuals(x: np.ndarray) -> np.ndarray:
        k, d, poses = split(x)
        cam = _rotate(poses[view, :3], obj) + poses[view, 3:]
        return project(cam, k, d).ravel() - img

    def jacobian(x: np.ndarray) -> np.ndarray:
        # Central differences; a view's residuals depend on its own pose only, so one
        # evaluation moves the same pose component of every view at once.
        jac = np.zeros((len(img), len(x)))
        for c in range(m):
            h = 1e-6 * max(1.0, abs(x[c]))
            e = np.zeros_like(x)
            e[c] = h
            jac[:, c] = (residuals(x + e) - residuals(x - e)) / (2 * h)
        rows = np.arange(len(img))
        for j in range(6):
            h = 1e-7
            e = np.zeros_like(x)
            e[m + j :: 6] = h
            jac[rows, m + 6 * row_view + j] = (residuals(x + e) - residuals(x - e)) / (2 * h)
        return jac

    # Levenberg-Marquardt (MINPACK, no threaded LAPACK: dense SVDs in scipy's trf crawl on a
    # busy machine), made robust by reweighting: Huber weights per corner, twice.
    x = poses0 if fix_intrinsics else np.r_[intr0, poses0]
    sw = np.ones(len(img))
    for _ in range(1 if robust_px is None else 3):
        w = sw
        sol = least_squares(
            lambda x, w=w: residuals(x) * w,
            x,
            jac=lambda x, w=w: jacobian(x) * w[:, None],
            method="lm",
            xtol=1e-10,
            ftol=1e-12,
            max_nfev=max_iterations,
        )
        x = sol.x
        if robust_px is not None:
            err = np.linalg.norm(residuals(x).reshape(-1, 2), axis=1)
            sw = np.repeat(np.sqrt(np.minimum(1.0, robust_px / np.maximum(err, 1e-12))), 2)
    k, d, poses = split(x)
    rms = float(np.sqrt(np.mean(residuals(x).reshape(-1, 2) ** 2) * 2))
    return rms, k, d.copy(), list(poses[:, :3]), list(poses[:, 3:])


def solve_pnp(
    object_points: list[np.ndarray], image_points: list[np.ndarray], K: np.ndarray, D: np.ndarray
) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """camera_T_target poses (rvecs, tvecs) of planar targets in several views, and each rms.

    Each view starts from OpenCV's planar PnP (IPPE) on the rays of its points less than 80
    degrees off the axis; one joint `refine` of all poses then uses every point.
    """
    import cv2

    rvecs, tvecs = [], []
    for o, p in zip(object_points, image_points, strict=True):
        obj, img = np.asarray(o, float).reshape(-1, 3), np.asarray(p, float).reshape(-1, 2)
        ray = rays(img, K, D, theta_max=np.deg2rad(80.0))
        use = np.isfinite(ray[:, 2])
        ok = False
        if use.sum() >= 4:
            plane = ray[use, :2] / ray[use, 2:]
            ok, r, t = cv2.solvePnP(obj[use], plane, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
            ok = ok and bool(np.isfinite(r).all() and np.isfinite(t).all())
        rvecs.append(np.ravel(r) if ok else np.zeros(3))
        tvecs.append(np.ravel(t) if ok else np.array([0.0, 0.0, 0.3]))
    if not rvecs:
        return [], [], np.zeros(0)
    _, _, _, rvecs, tvecs = refine(
        object_points, image_points, K, D, rvecs, tvecs, robust_px=None, fix_intrinsics=True
    )
    rms = []
    for o, p, r, t in zip(object_points, image_points, rvecs, tvecs, strict=True):
        cam = _rotate(np.tile(r, (len(o), 1)), np.asarray(o, float)) + t
        rms.append(np.sqrt(np.mean(np.sum((project(cam, K, D) - p) ** 2, axis=1))))
    return rvecs, tvecs, np.array(rms)
