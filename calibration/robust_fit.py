"""A fisheye fit that tolerates bad corners: robust down-weighting, then plain least squares.

The down-weighting scale comes from the data: a robust sigma (1.4826 x the median absolute
error per axis) of the current fit, so a lens whose corners are 0.7 px noisy is treated
like one whose corners are 0.1 px noisy, only scaled. Gross errors are then dropped, and
a plain least-squares solve on the rest gives the result: the Huber weights alone would
bias it, since they also touch good corners in the tails. Real corner errors have heavy
tails (the largest of OpenCV's clean 34-view test set lies 6.9 robust sigmas out), so only
corners beyond 8 robust sigmas count as gross errors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uvta.calibration import bundle, fisheye

HUBER_SIGMAS = 2.5  # corners beyond this many robust sigmas are down-weighted
ROBUST_ROUNDS = 2  # enough to tell the gross errors; the plain finish sets the result
INLIER_SIGMAS = 8.0  # beyond this many robust sigmas a corner is a gross error


@dataclass
class Fit:
    """A solution, its robust scale and which corners it keeps."""

    state: bundle.State
    sigma_px: float  # robust per-axis sigma of the errors: the robust cost compared
    robust_rms_px: float  # rms of all corners at the down-weighted solution
    inliers: np.ndarray  # (N,) bool
    rms_px: float = float("nan")  # rms of the inliers after the plain finish


def robust_sigma(err: np.ndarray) -> float:
    """1.4826 x the median absolute per-axis error: sigma of the bulk, blind to outliers."""
    return float(1.4826 * np.median(np.abs(err))) if err.size else float("nan")


def start_state(
    b: bundle.Bundle,
    obj: list[np.ndarray],
    img: list[np.ndarray],
    K: np.ndarray,
    D: np.ndarray | None = None,
) -> bundle.State:
    """K, D with every view's pose from planar PnP on its rays (the solve refines them)."""
    D = np.zeros(4) if D is None else D
    rvecs, tvecs = fisheye.planar_poses(obj, img, K, D)
    intr = np.r_[K[0, 0], K[1, 1], K[0, 2], K[1, 2], np.ravel(D)[:4]].astype(float)
    return bundle.State(intr, bundle.rotation_matrices(np.array(rvecs)), np.array(tvecs))


def _rms(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def valid(st: bundle.State, size: tuple[int, int]) -> bool:
    """Finite, positive focal lengths, principal point on the image."""
    fx, fy, cx, cy = st.intr[:4]
    return bool(
        np.all(np.isfinite(st.intr))
        and fx > 0
        and fy > 0
        and 0 <= cx <= size[0]
        and 0 <= cy <= size[1]
        and 0.5 < fx / fy < 2.0
    )


def plain_solve(b: bundle.Bundle, start: bundle.State, max_iterations: int = 100) -> Fit:
    """Least squares on every corner, with the robust sigma of its errors (to rank starts)."""
    st, _ = bundle.solve(b, start, max_iterations=max_iterations)
    err = bundle.residuals(b, st)
    return Fit(st, robust_sigma(err), _rms(err), np.ones(len(err), bool))


def robust_solve(b: bundle.Bundle, start: Fit, max_iterations: int = 100) -> Fit:
    """Huber reweighting at the data's own scale from a plain solve (no finish yet)."""
    st = start.state
    for _ in range(ROBUST_ROUNDS):
        err = bundle.residuals(b, st)
        c = HUBER_SIGMAS * max(robust_sigma(err), 1e-6)
        norm = np.linalg.norm(err, axis=1)
        w = np.sqrt(np.minimum(1.0, c / np.maximum(norm, 1e-12)))
        st, _ = bundle.solve(b, st, w, max_iterations=max_iterations)
    err = bundle.residuals(b, st)
    sigma = robust_sigma(err)
    inliers = np.linalg.norm(err, axis=1) <= INLIER_SIGMAS * sigma
    return Fit(st, sigma, _rms(err), inliers)


def finish(b: bundle.Bundle, fit: Fit, max_iterations: int = 100) -> Fit:
    """Plain least squares on the inliers of `fit`."""
    st, _ = bundle.solve(b, fit.state, fit.inliers.astype(float), max_iterations=max_iterations)
    err = bundle.residuals(b, st)
    return Fit(st, robust_sigma(err), fit.robust_rms_px, fit.inliers, _rms(err[fit.inliers]))
