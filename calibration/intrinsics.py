"""Fisheye intrinsics (Kannala-Brandt: K and 4 coefficients) from views of a planar board.

Several starts compete: `cv2.fisheye.calibrate` from a rough focal length (its own
initialisation fails on some inputs), and that focal length times 0.85, 1 and 1.18 with no
distortion (the rough guess assumes an ideal equidistant lens and can be off by 15% for a
real one). Each start is fitted robustly at the data's own noise scale
(`uvta.calibration.robust_fit`), with a projection that also holds beyond 90 degrees off
the axis; the tightest fit wins and a plain least-squares solve on its inlier corners
finishes it. OpenCV's result is kept whenever it fits those corners better. Views that fit
far worse than the rest are dropped once. A k-fold held-out error says whether the result
generalises (`uvta.calibration.holdout`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uvta.calibration import bundle, fisheye
from uvta.calibration.charuco import Detection
from uvta.calibration.holdout import HeldOut, held_out_error
from uvta.calibration.lens_search import Search, best_fit, camera_matrix
from uvta.calibration.robust_fit import Fit
from uvta.rig_calibration import CalibrationError

CELL_NAMES = (
    ("top-left", "top", "top-right"),
    ("left", "centre", "right"),
    ("bottom-left", "bottom", "bottom-right"),
)


@dataclass(frozen=True)
class IntrinsicsConfig:
    """Acceptance thresholds and solver settings (the rms limit is the caller's:
    `default_max_rms`)."""

    min_views: int = 6
    outlier_factor: float = 3.0  # drop views whose rms exceeds this times the median
    outlier_floor_px: float = 0.5  # ... and this
    focal_guess_px: float | None = None  # None: search the focal length that fits views best
    min_cell_share: float = 0.02  # of all corners, per 3x3 cell, before coverage is poor
    max_iterations: int = 100
    folds: int = 4  # k of the k-fold held-out error (0: none)


def default_max_rms(size: tuple[int, int]) -> float:
    """The default rms limit: 1 px per 1000 px of image diagonal, at least 1 px.

    Corner noise grows with resolution (a 1920x1208 fisheye fits 1.3 px where a 640x480
    one fits 0.3), so a fixed limit refuses good high-resolution results.
    """
    return max(1.0, float(np.hypot(*size)) / 1000.0)


@dataclass
class IntrinsicsResult:
    """A fisheye calibration and how well it fits."""

    K: np.ndarray
    D: np.ndarray
    image_size: tuple[int, int]  # (width, height)
    rms_px: float  # plain least squares on the inlier corners
    per_view: list[dict[str, Any]]  # {"view", "rms_px", "corners", "dropped"} of each used view
    rejected: list[dict[str, str]]  # {"view", "reason"} of each view left out
    coverage: np.ndarray  # (3, 3) corners per image cell, row-major from the top-left
    warnings: list[str] = field(default_factory=list)
    solver: str = ""
    robust_rms_px: float = float("nan")  # all corners, at the down-weighted solution
    robust_sigma_px: float = float("nan")  # the noise scale the down-weighting used
    corners_dropped: int = 0
    held_out: HeldOut | None = None
    opencv: dict[str, Any] = field(default_factory=dict)
    # per used view: its corners (N, 2) px, their residuals (N, 2) px and inlier flags (N,),
    # for the report's coverage and residual plots (not part of the JSON document)
    corners: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=list)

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
            "robust_rms_px": self.robust_rms_px,
            "robust_sigma_px": self.robust_sigma_px,
            "corners_dropped": self.corners_dropped,
            "held_out": None if self.held_out is None else self.held_out.to_dict(),
            "views_used": self.views_used,
            "per_view": self.per_view,
            "rejected": self.rejected,
            "coverage_corners_3x3": self.coverage.astype(int).tolist(),
            "warnings": self.warnings,
            "solver": self.solver,
            "opencv": self.opencv,
        }


def _per_view_rms(views: list[Detection], fit: Fit) -> np.ndarray:
    """rms of each view's inlier corners."""
    b = bundle.Bundle.of([v.object_points for v in views], [v.image_points for v in views])
    sq = np.sum(bundle.residuals(b, fit.state) ** 2, axis=1) * fit.inliers
    n = np.bincount(b.view, weights=fit.inliers.astype(float), minlength=len(views))
    rms = np.sqrt(np.bincount(b.view, weights=sq, minlength=len(views)) / np.maximum(n, 1))
    return np.where(n >= 4, rms, np.inf)  # a view of (nearly) only gross errors is an outlier


def _search(views: list[Detection], size: tuple[int, int], cfg: IntrinsicsConfig) -> Search:
    found = best_fit(
        [v.object_points for v in views],
        [v.image_points for v in views],
        size,
        cfg.focal_guess_px,
        cfg.max_iterations,
    )
    if found is None:
        raise CalibrationError(
            "the fisheye solve diverged from every start (cv2.fisheye.calibrate's result and "
            "three focal guesses); pass --focal-guess PX near the lens's focal length in pixels"
        )
    return found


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
    found = _search(views, size, cfg)
    errors = _per_view_rms(views, found.fit)
    limit = max(cfg.outlier_factor * float(np.median(errors)), cfg.outlier_floor_px)
    if (errors > limit).any() and (errors <= limit).sum() >= cfg.min_views:
        rejected += [
            {
                "view": v.name,
                "reason": f"outlier: {e:.2f} px rms"
                if np.isfinite(e)
                else "outlier: fewer than 4 corners fit the lens",
            }
            for v, e in zip(views, errors, strict=True)
            if e > limit
        ]
        views = [v for v, e in zip(views, errors, strict=True) if e <= limit]
        found = _search(views, size, cfg)
        errors = _per_view_rms(views, found.fit)
    fit = found.fit
    counts = [len(v.ids) for v in views]
    kept = np.split(fit.inliers, np.cumsum(counts)[:-1])
    per_view = [
        {"view": v.name, "rms_px": round(float(e), 4), "corners": n, "dropped": int(n - k.sum())}
        for v, e, n, k in zip(views, errors, counts, kept, strict=True)
    ]
    K, D = camera_matrix(*fit.state.intr[:4]), fit.state.intr[4:].copy()
    held = None
    if cfg.folds:
        held = held_out_error(
            [v.object_points[k] for v, k in zip(views, kept, strict=True)],
            [v.image_points[k] for v, k in zip(views, kept, strict=True)],
            fit.state,
            cfg.folds,
        )
    grid = coverage_grid(views, size)
    result = IntrinsicsResult(
        K, D, size, fit.rms_px, per_view, rejected, grid, solver=found.how,
        robust_rms_px=fit.robust_rms_px, robust_sigma_px=fit.sigma_px,
        corners_dropped=int((~fit.inliers).sum()), held_out=held, opencv=found.opencv,
    )  # fmt: skip
    b = bundle.Bundle.of([v.object_points for v in views], [v.image_points for v in views])
    res = np.split(bundle.residuals(b, fit.state), np.cumsum(counts)[:-1])
    result.corners = [(v.image_points, r, k) for v, r, k in zip(views, res, kept, strict=True)]
    warn = coverage_warning(grid, _visible_cells(K, D, size), cfg.min_cell_share)
    if warn:
        result.warnings.append(warn)
    if held is not None and held.rms_px > 2.0 * fit.rms_px:
        result.warnings.append(
            f"held-out error {held.rms_px:.2f} px is over twice the fit's rms "
            f"{fit.rms_px:.2f} px: the model fits these views' noise; add more varied views"
        )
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
