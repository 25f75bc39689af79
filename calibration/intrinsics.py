"""Fisheye intrinsics (Kannala-Brandt: K and 4 coefficients) from ChArUco views.

`cv2.fisheye.calibrate` starts from the intrinsic guess it is given (its own initialisation
fails on some inputs), so a rough K goes in with CALIB_USE_INTRINSIC_GUESS: the focal length
under which an ideal equidistant lens fits the views best (a 1-D search over per-view PnP).
OpenCV's result is then refined with a projection that also holds beyond 90 degrees off the
axis (`uvta.calibration.fisheye.refine`), or, when OpenCV gives up on such points, the refinement
starts from the guess. Views that fit far worse than the rest are dropped once.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from uvta.calibration import fisheye
from uvta.calibration.charuco import Detection

from uvta.rig_calibration import CalibrationError

CELL_NAMES = (
    ("top-left", "top", "top-right"),
    ("left", "centre", "right"),
    ("bottom-left", "bottom", "bottom-right"),
)


@dataclass(frozen=True)
class IntrinsicsConfig:
    """Acceptance thresholds and solver settings."""

    max_rms_px: float = 1.0  # refuse a result that fits worse (unless forced)
    min_views: int = 6
    outlier_factor: float = 3.0  # drop views whose rms exceeds this times the median
    outlier_floor_px: float = 0.5  # ... and this
    focal_guess_px: float | None = None  # None: search the focal length that fits views best
    min_cell_share: float = 0.02  # of all corners, per 3x3 cell, before coverage is poor
    max_iterations: int = 100


@dataclass
class IntrinsicsResult:
    """A fisheye calibration and how well it fits."""

    K: np.ndarray
    D: np.ndarray
    image_size: tuple[int, int]  # (width, height)
    rms_px: float
    per_view: list[dict[str, Any]]  # {"view", "rms_px", "corners"} of each used view
    rejected: list[dict[str, str]]  # {"view", "reason"} of each view left out
    coverage: np.ndarray  # (3, 3) corners per image cell, row-major from the top-left
    warnings: list[str] = field(default_factory=list)
    solver: str = ""

    @property
    def views_used(self) -> int:
        """Views in the final solve."""
        return len(self.per_view)

    def to_dict(self) -> dict[str, Any]:
        """The JSON document (`uvta-calibrate intrinsics --out`)."""
        return {
            "model": "kannala-brandt (cv2.fisheye)",
            "K": self.K.tolist(),
            "D": self.D.reshape(-1).tolist(),
            "image_size": list(self.image_size),
            "rms_px": self.rms_px,
            "views_used": self.views_used,
            "per_view": self.per_view,
            "rejected": self.rejected,
            "coverage_corners_3x3": self.coverage.astype(int).tolist(),
            "warnings": self.warnings,
            "solver": self.solver,
        }


def _solve(
    views: list[Detection], size: tuple[int, int], f0: float, iterations: int
) -> tuple[float, np.ndarray, np.ndarray, list, list]:
    obj = [v.object_points.reshape(-1, 1, 3).astype(np.float64) for v in views]
    img = [v.image_points.reshape(-1, 1, 2).astype(np.float64) for v in views]
    K0 = np.array([[f0, 0.0, size[0] / 2.0], [0.0, f0, size[1] / 2.0], [0.0, 0.0, 1.0]])
    flags = (
        cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
        | cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC
        | cv2.fisheye.CALIB_FIX_SKEW
    )
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, iterations, 1e-12)
    rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
        obj, img, size, K0, np.zeros((4, 1)), flags=flags, criteria=criteria
    )
    return float(rms), K, D.reshape(4), list(rvecs), list(tvecs)


def _per_view_rms(
    views: list[Detection], K: np.ndarray, D: np.ndarray, rvecs: list, tvecs: list
) -> np.ndarray:
    out = []
    for v, r, t in zip(views, rvecs, tvecs, strict=True):
        R, _ = cv2.Rodrigues(r)
        cam = v.object_points @ R.T + np.ravel(t)
        px = fisheye.project(cam, K, D)
        out.append(float(np.sqrt(np.mean(np.sum((px - v.image_points) ** 2, axis=1)))))
    return np.array(out)


def focal_guess(views: list[Detection], size: tuple[int, int]) -> float:
    """A rough focal length (px): the equidistant lens (D = 0) under which views fit best."""

    def misfit(f: float) -> float:
        K0 = np.array([[f, 0.0, size[0] / 2.0], [0.0, f, size[1] / 2.0], [0.0, 0.0, 1.0]])
        errs = []
        for v in views[:: max(1, len(views) // 8)]:  # a few views pin a rough focal length
            obj = v.object_points.reshape(-1, 1, 3)
            ok, r, t = cv2.fisheye.solvePnP(obj, v.image_points.reshape(-1, 1, 2), K0, np.zeros(4))
            if not ok:
                continue
            px, _ = cv2.fisheye.projectPoints(obj, r, t, K0, np.zeros(4))
            errs.append(np.sqrt(np.mean(np.sum((px.reshape(-1, 2) - v.image_points) ** 2, 1))))
        return float(np.median(errs)) if errs else np.inf

    coarse = size[0] / np.pi * np.geomspace(0.35, 3.0, 15)
    best = coarse[int(np.argmin([misfit(f) for f in coarse]))]
    fine = best * np.geomspace(0.9, 1.1, 7)
    return float(fine[int(np.argmin([misfit(f) for f in fine]))])


def _pnp(views: list[Detection], K: np.ndarray, D: np.ndarray) -> tuple[list, list]:
    """Every view's pose under K, D (OpenCV folds points beyond 90 degrees; this does not)."""
    rvecs, tvecs, _ = fisheye.solve_pnp(
        [v.object_points for v in views], [v.image_points for v in views], K, D
    )
    return rvecs, tvecs


def _best_solve(
    views: list[Detection], size: tuple[int, int], config: IntrinsicsConfig
) -> tuple[float, np.ndarray, np.ndarray, list, list, str]:
    """cv2.fisheye.calibrate from the focal guess, then a joint refinement of its result.

    OpenCV re-initialises every view's pose by undistorting its points at each iteration and
    stops when a point near 90 degrees off the axis cannot be undistorted; the refinement
    then starts from the guess instead. Returns (rms, K, D, rvecs, tvecs, how).
    """
    f0 = config.focal_guess_px or focal_guess(views, size)
    K, D = np.array([[f0, 0.0, size[0] / 2.0], [0.0, f0, size[1] / 2.0], [0.0, 0.0, 1.0]]), None
    try:
        _, K_cv, D_cv, _, _ = _solve(views, size, f0, config.max_iterations)
        if np.all(np.isfinite(K_cv)) and abs(K_cv[0, 0] / f0 - 1) < 0.15:  # the guess is ~5% off
            K, D, how = K_cv, D_cv, "cv2.fisheye.calibrate, refined"
        else:
            fx = K_cv[0, 0]
            how = f"refined from the focal guess (cv2.fisheye.calibrate diverged to fx {fx:.0f})"
    except cv2.error as e:
        problem = str(e).strip().splitlines()[-1].strip("> ")
        how = f"refined from the focal guess (cv2.fisheye.calibrate: {problem})"
    D = np.zeros(4) if D is None else D
    # OpenCV's per-view poses are wrong for views reaching past 90 degrees: redo them all
    rvecs, tvecs = _pnp(views, K, D)
    obj = [v.object_points for v in views]
    img = [v.image_points for v in views]
    rms, K, D, rvecs, tvecs = fisheye.refine(obj, img, K, D, rvecs, tvecs)
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise CalibrationError(
            f"the fisheye solve diverged from a focal guess of {f0:.0f} px; pass "
            "--focal-guess PX near the lens's focal length in pixels"
        )
    return rms, K, D, rvecs, tvecs, how


def coverage_grid(views: list[Detection], size: tuple[int, int]) -> np.ndarray:
    """Corners of `views` in each cell of a 3x3 grid over the image, (3, 3) row-major."""
    grid = np.zeros((3, 3))
    for v in views:
        col = np.clip((v.image_points[:, 0] * 3 / size[0]).astype(int), 0, 2)
        row = np.clip((v.image_points[:, 1] * 3 / size[1]).astype(int), 0, 2)
        np.add.at(grid, (row, col), 1)
    return grid


def _visible_cells(K: np.ndarray, D: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Which 3x3 cells lie mostly inside the lens's 90-degree image circle."""
    w, h = size
    v, u = np.mgrid[0:h:8, 0:w:8].astype(float)
    inside = np.isfinite(fisheye.rays(np.stack([u, v], -1), K, D, theta_max=np.pi / 2)[..., 2])
    rows = np.clip((v * 3 / h).astype(int), 0, 2)
    cols = np.clip((u * 3 / w).astype(int), 0, 2)
    share = np.zeros((3, 3))
    total = np.zeros((3, 3))
    np.add.at(share, (rows, cols), inside)
    np.add.at(total, (rows, cols), 1)
    return share / total > 0.3


def coverage_warning(grid: np.ndarray, visible: np.ndarray, min_share: float) -> str | None:
    """A warning naming the poorly covered image regions, or None."""
    need = max(4.0, min_share * grid.sum())
    poor = [
        CELL_NAMES[r][c] for r in range(3) for c in range(3) if visible[r, c] and grid[r, c] < need
    ]
    if not poor:
        return None
    counts = " / ".join(" ".join(f"{int(n):4d}" for n in row) for row in grid)
    return (
        f"poor coverage of the image at {', '.join(poor)} (corners per 3x3 cell: {counts}); "
        "add views with the board there, the lens edge matters most for a fisheye"
    )


def calibrate(
    detections: list[Detection], config: IntrinsicsConfig | None = None
) -> IntrinsicsResult:
    """Fisheye intrinsics from detections (unusable ones are listed as rejected)."""
    cfg = config or IntrinsicsConfig()
    views = [d for d in detections if d.usable]
    rejected = [{"view": d.name, "reason": d.reason} for d in detections if not d.usable]
    if len(views) < cfg.min_views:
        raise CalibrationError(f"only {len(views)} usable views; need at least {cfg.min_views}")
    size = views[0].image_size
    rms, K, D, rvecs, tvecs, how = _best_solve(views, size, cfg)
    errors = _per_view_rms(views, K, D, rvecs, tvecs)
    limit = max(cfg.outlier_factor * float(np.median(errors)), cfg.outlier_floor_px)
    if (errors > limit).any() and (errors <= limit).sum() >= cfg.min_views:
        rejected += [
            {"view": v.name, "reason": f"outlier: {e:.2f} px rms"}
            for v, e in zip(views, errors, strict=True)
            if e > limit
        ]
        views = [v for v, e in zip(views, errors, strict=True) if e <= limit]
        rms, K, D, rvecs, tvecs, how = _best_solve(views, size, cfg)
        errors = _per_view_rms(views, K, D, rvecs, tvecs)
    per_view = [
        {"view": v.name, "rms_px": round(float(e), 4), "corners": len(v.ids)}
        for v, e in zip(views, errors, strict=True)
    ]
    grid = coverage_grid(views, size)
    result = IntrinsicsResult(K, D, size, rms, per_view, rejected, grid, solver=how)
    warn = coverage_warning(grid, _visible_cells(K, D, size), cfg.min_cell_share)
    if warn:
        result.warnings.append(warn)
    return result


def load_intrinsics(path: Path) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """K, D and image size from an intrinsics JSON or a rig calibration's `intrinsics`."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationError(
            f"{path}: not found, so no camera intrinsics; run uvta-calibrate intrinsics first "
            "or pass --intrinsics FILE"
        ) from None
    except (OSError, ValueError) as e:
        raise CalibrationError(f"{path}: cannot read the intrinsics ({e})") from None
    section = doc.get("sections", {}).get("intrinsics", doc) if isinstance(doc, dict) else {}
    try:
        K = np.asarray(section["K"], dtype=float).reshape(3, 3)
        D = np.asarray(section["D"], dtype=float).reshape(4)
        w, h = (int(x) for x in section["image_size"])
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(
            f"{path}: no camera intrinsics (K, D, image_size) in it; run uvta-calibrate "
            "intrinsics first"
        ) from None
    return K, D, (w, h)
