"""The competing starts of a fisheye solve and the choice between them, told truthfully.

`best_fit` runs `cv2.fisheye.calibrate` from a rough focal length and robust fits from
several focal lengths, keeps the tightest (lowest robust sigma), finishes it with plain
least squares on its inliers, and keeps OpenCV's result instead whenever that fits the
same corners better. `how` in its answer says which start won and what OpenCV did.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from uvta.calibration import bundle, fisheye
from uvta.calibration.robust_fit import (
    Fit,
    finish,
    plain_solve,
    robust_solve,
    start_state,
    valid,
)

OPENCV = "cv2.fisheye.calibrate"
FOCAL_FACTORS = (1.0, 0.85, 1.18)  # around the equidistant guess: real lenses differ by ~15%


def camera_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """A skew-free 3x3 camera matrix."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def focal_guess(obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int]) -> float:
    """A rough focal length (px): the equidistant lens (D = 0) under which views fit best."""
    picks = list(range(0, len(obj), max(1, len(obj) // 6)))  # a few views pin a rough focal

    worst = float(np.hypot(*size))  # a view that cannot be posed fits no better than this

    def misfit(f: float) -> float:
        K = camera_matrix(f, f, size[0] / 2.0, size[1] / 2.0)
        errs = []
        for i in picks:
            # equidistant rays: the angle off the axis is the radius over f
            xy = (img[i] - K[:2, 2]) / f
            theta = np.linalg.norm(xy, axis=1)
            use = theta < np.deg2rad(80.0)
            ok = use.sum() >= max(6, len(use) // 2)  # too short a focal leaves few corners
            if ok:
                plane = xy[use] * (np.tan(theta[use]) / np.maximum(theta[use], 1e-12))[:, None]
                ok, r, t = cv2.solvePnP(
                    obj[i][use], plane, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE
                )
            if not ok:
                errs.append(worst)
                continue
            cam = obj[i] @ cv2.Rodrigues(r)[0].T + np.ravel(t)
            e = fisheye.project(cam, K, np.zeros(4)) - img[i]
            rms = float(np.sqrt(np.mean(np.sum(e**2, axis=1))))
            errs.append(min(rms, worst) if np.isfinite(rms) else worst)
        return float(np.median(errs))

    coarse = size[0] / np.pi * np.geomspace(0.35, 3.0, 12)  # steps of 21%
    best = coarse[int(np.argmin([misfit(f) for f in coarse]))]
    fine = best * np.geomspace(0.88, 1.12, 5)
    return float(fine[int(np.argmin([misfit(f) for f in fine]))])


def opencv_calibrate(
    obj: list[np.ndarray], img: list[np.ndarray], size: tuple[int, int], f0: float, iterations: int
) -> tuple[float, np.ndarray, np.ndarray]:
    """`cv2.fisheye.calibrate` from the guess f0: (its rms, K, D); cv2.error when it fails."""
    K0 = camera_matrix(f0, f0, size[0] / 2.0, size[1] / 2.0)
    flags = (
        cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
        | cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC
        | cv2.fisheye.CALIB_FIX_SKEW
    )
    # a start only (the refinement converges it): OpenCV's own test criteria, not tighter
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, min(iterations, 20), 1e-6)
    rms, K, D, _, _ = cv2.fisheye.calibrate(
        [o.reshape(-1, 1, 3).astype(np.float64) for o in obj],
        [p.reshape(-1, 1, 2).astype(np.float64) for p in img],
        size,
        K0,
        np.zeros((4, 1)),
        flags=flags,
        criteria=criteria,
    )
    return float(rms), K, D.reshape(4)


def _opencv_reason(e: cv2.error) -> str:
    """OpenCV's own words for a failure, without its source paths."""
    text = " ".join(str(getattr(e, "err", "") or e).replace("> ", " ").split())
    return text if len(text) <= 200 else text[:197] + "..."


@dataclass
class Search:
    """The finished fit and how it was reached."""

    fit: Fit
    how: str
    focal_guess_px: float
    opencv: dict[str, object]  # what cv2.fisheye.calibrate did: fx, rms_px or error


def best_fit(
    obj: list[np.ndarray],
    img: list[np.ndarray],
    size: tuple[int, int],
    f0: float | None = None,
    iterations: int = 100,
) -> Search | None:
    """The tightest of the starts, finished; None when every start fails."""
    guess = f0 or focal_guess(obj, img, size)
    b = bundle.Bundle.of(obj, img)
    opencv: dict[str, object] = {"focal_guess_px": round(guess, 2)}
    # OpenCV runs in a thread (it releases the GIL) while the focal starts are solved
    with ThreadPoolExecutor(max_workers=1) as pool:
        job = pool.submit(opencv_calibrate, obj, img, size, guess, iterations)
        fits: list[tuple[str, Fit]] = []
        for m in FOCAL_FACTORS:
            f = guess * m
            K = camera_matrix(f, f, size[0] / 2, size[1] / 2)
            fit = plain_solve(b, start_state(b, obj, img, K), iterations)
            fits.append((f"focal {f:.0f} px", fit))
        try:
            rms_cv, K_cv, D_cv = job.result()
            opencv.update(fx=float(K_cv[0, 0]), fy=float(K_cv[1, 1]), rms_px=rms_cv)
            if np.all(np.isfinite(K_cv)) and np.all(np.isfinite(D_cv)) and K_cv[0, 0] > 0:
                st = start_state(b, obj, img, K_cv, D_cv)
                fits.insert(0, (OPENCV, plain_solve(b, st, iterations)))
            else:
                opencv["error"] = "a non-finite or negative result"
        except cv2.error as e:
            opencv["error"] = _opencv_reason(e)
    fits = [(lab, fit) for lab, fit in fits if valid(fit.state, size) and np.isfinite(fit.sigma_px)]
    if not fits:
        return None
    # each start is ranked by the robust sigma of its least-squares minimum (the median
    # ignores gross errors); only the winner is reweighted, which is where the time goes
    label, best = min(fits, key=lambda lf: lf[1].sigma_px)
    cv_fit = next((f for lab, f in fits if lab == OPENCV), None)
    if cv_fit is not None and cv_fit.sigma_px <= best.sigma_px * (1 + 1e-4):
        label, best = OPENCV, cv_fit  # the same minimum: say OpenCV's
    best = robust_solve(b, best, iterations)
    done = finish(b, best, iterations)
    how = _describe(label, opencv, fits, best)
    if cv_fit is not None and label != OPENCV:
        # trust OpenCV whenever it fits the same corners better
        cv_done = finish(b, Fit(cv_fit.state, cv_fit.sigma_px, cv_fit.robust_rms_px, best.inliers))
        if cv_done.rms_px < done.rms_px - 1e-9:
            how = (
                f"cv2.fisheye.calibrate from a focal guess of {guess:.0f} px, refined: it fits "
                f"the inlier corners better ({cv_done.rms_px:.3f} px) than the start from "
                f"{label} ({done.rms_px:.3f} px)"
            )
            done = cv_done
    return Search(done, how, guess, opencv)


def _describe(label: str, opencv: dict[str, object], fits: list[tuple[str, Fit]], best: Fit) -> str:
    guess = float(opencv["focal_guess_px"])  # type: ignore[arg-type]
    if "error" in opencv:
        cv = f"cv2.fisheye.calibrate from a focal guess of {guess:.0f} px failed: {opencv['error']}"
    else:
        cv = (
            f"cv2.fisheye.calibrate from a focal guess of {guess:.0f} px gave fx "
            f"{opencv['fx']:.2f}, rms {opencv['rms_px']:.3f} px"
        )
    if label == OPENCV:
        n = len(fits)
        return f"{cv}; refined (robust sigma {best.sigma_px:.3f} px), the tightest of {n} starts"
    cv_fit = next((f for lab, f in fits if lab == OPENCV), None)
    worse = (
        f"; its refinement fits looser (robust sigma {cv_fit.sigma_px:.3f} px)"
        if cv_fit is not None
        else ""
    )
    return (
        f"{cv}{worse}; kept the start from {label} (robust sigma {best.sigma_px:.3f} px), "
        f"the tightest of {len(fits)} starts"
    )
