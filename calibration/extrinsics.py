"""Hand-eye calibration: the camera in the wrist tracker frame, and the wrist frame from it.

With the board fixed on the table and the camera on the tracked wrist, each view i gives
    reference_T_board = reference_T_tracker_i @ tracker_T_camera @ camera_T_board_i,
i.e. AX = ZB with two unknowns, X = tracker_T_camera and Z = reference_T_board.
`cv2.calibrateRobotWorldHandEye` solves both in closed form (world = board, base =
reference, gripper = tracker); `cv2.calibrateHandEye` solves X from relative motions and
serves as a cross-check. A bundle adjustment then refines X and Z from the board corners'
pixels and the tracker poses together, each weighted by its noise.

The wrist frame is defined by the robot (paper, Appendix A): camera-to-wrist must equal the
robot's camera-to-end-effector transform, so wrist_T_camera := ee_T_camera and
wrist_T_tracker := wrist_T_camera @ camera_T_tracker.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from uvta.calibration import fisheye
from uvta.rig_calibration import CalibrationError
from uvta.tomlsection import tomllib

HAND_EYE_METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
ROBOT_WORLD_METHODS = {
    "shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
    "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI,
}


def _T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R, np.ravel(t)
    return m


def _inv(T: np.ndarray) -> np.ndarray:
    return _T(T[:3, :3].T, -T[:3, :3].T @ T[:3, 3])


def _exp(v: np.ndarray) -> np.ndarray:
    return _T(Rotation.from_rotvec(v[:3]).as_matrix(), v[3:])


def difference(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(rotation deg, translation mm) between two transforms."""
    d = _inv(A) @ B
    return float(np.degrees(Rotation.from_matrix(d[:3, :3]).magnitude())), float(
        np.linalg.norm(A[:3, 3] - B[:3, 3]) * 1000
    )


@dataclass
class HandEyeView:
    """One usable view: the wrist tracker in the reference frame, and the board in the camera."""

    name: str
    reference_T_tracker: np.ndarray
    camera_T_board: np.ndarray
    object_points: np.ndarray  # (N, 3) board frame
    image_points: np.ndarray  # (N, 2) px
    pnp_rms_px: float = 0.1  # how well the board pose alone fits the corners


@dataclass
class HandEyeResult:
    """The hand-eye solution, its residuals and the cross-checks."""

    tracker_T_camera: np.ndarray
    reference_T_board: np.ndarray
    residual_mm: np.ndarray  # per view: |translation| of Z^-1 A X B
    residual_deg: np.ndarray  # per view: rotation of Z^-1 A X B
    reprojection_px: np.ndarray  # per view rms
    views: list[str]
    cross_checks: dict[str, dict[str, float]] = field(default_factory=dict)
    rejected: list[dict[str, str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    board_scale: float = 1.0  # tracker metres per board metre (1 when --square is right)
    # per used view: its corners (N, 2) px and their reprojection errors (N, 2) px (report)
    corners: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""

        def stats(x: np.ndarray) -> dict[str, float]:
            return {"rms": float(np.sqrt(np.mean(x**2))), "max": float(np.max(x))}

        return {
            "tracker_T_camera": self.tracker_T_camera.tolist(),
            "camera_T_tracker": _inv(self.tracker_T_camera).tolist(),
            "reference_T_board": self.reference_T_board.tolist(),
            "residual_mm": stats(self.residual_mm),
            "residual_deg": stats(self.residual_deg),
            "reprojection_px": stats(self.reprojection_px),
            "views_used": len(self.views),
            "views": self.views,
            "cross_checks": self.cross_checks,
            "board_scale": self.board_scale,
            "rejected": self.rejected,
            "warnings": self.warnings,
        }


def _split(views: list[HandEyeView]) -> tuple[list, ...]:
    A = [v.reference_T_tracker for v in views]
    B = [v.camera_T_board for v in views]
    tracker_T_ref = [_inv(a) for a in A]
    return A, B, tracker_T_ref


def _robot_world(views: list[HandEyeView], method: int) -> tuple[np.ndarray, np.ndarray]:
    """(X, Z) from cv2.calibrateRobotWorldHandEye."""
    _, B, tracker_T_ref = _split(views)
    R_b2w, t_b2w, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(
        [b[:3, :3] for b in B],
        [b[:3, 3:] for b in B],
        [g[:3, :3] for g in tracker_T_ref],
        [g[:3, 3:] for g in tracker_T_ref],
        method=method,
    )
    # outputs: board_T_reference and camera_T_tracker
    return _inv(_T(R_g2c, t_g2c)), _inv(_T(R_b2w, t_b2w))


def _hand_eye(views: list[HandEyeView], method: int) -> np.ndarray:
    """X from cv2.calibrateHandEye (eye in hand: gripper = tracker, base = reference)."""
    A, B, _ = _split(views)
    R, t = cv2.calibrateHandEye(
        [a[:3, :3] for a in A],
        [a[:3, 3:] for a in A],
        [b[:3, :3] for b in B],
        [b[:3, 3:] for b in B],
        method=method,
    )
    return _T(R, t)


def _residuals(views: list[HandEyeView], X: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, ...]:
    mm, deg = [], []
    for v in views:
        d, m = difference(Z, v.reference_T_tracker @ X @ v.camera_T_board)
        deg.append(d)
        mm.append(m)
    return np.array(mm), np.array(deg)


def _reprojection(
    views: list[HandEyeView], X: np.ndarray, Z: np.ndarray, K: np.ndarray, D: np.ndarray
) -> list[np.ndarray]:
    """Per view, the corners' pixel errors when the board is placed by A, X and Z."""
    tracker_T_ref = np.linalg.inv(np.array([v.reference_T_tracker for v in views]))
    cam_T_board = _inv(X)[None] @ tracker_T_ref @ Z[None]
    n = [len(v.object_points) for v in views]
    which = np.repeat(np.arange(len(views)), n)
    obj = np.concatenate([v.object_points for v in views])
    cam = np.einsum("nij,nj->ni", cam_T_board[which, :3, :3], obj) + cam_T_board[which, :3, 3]
    err = fisheye.project(cam, K, D) - np.concatenate([v.image_points for v in views])
    return np.split(err, np.cumsum(n)[:-1])


def _refine(
    views: list[HandEyeView],
    X0: np.ndarray,
    Z0: np.ndarray,
    K: np.ndarray,
    D: np.ndarray,
    sigma: tuple[float, float, float],
) -> tuple[np.ndarray, np.ndarray]:
    """X and Z by bundle adjustment: corner reprojection errors and tracker pose corrections.

    Both measurements are noisy: each view's tracker pose gets a correction with a Gaussian
    prior (`sigma` = pixel, tracker metres, tracker radians), so that neither the images nor
    the trackers are taken as exact (taking the trackers as exact doubles the rotation error
    at 0.1 deg of tracker noise).
    """
    sigma_px, sigma_m, sigma_rad = sigma
    n = len(views)
    A = np.array([v.reference_T_tracker for v in views])
    counts = [len(v.object_points) for v in views]
    which = np.repeat(np.arange(n), counts)
    obj = np.concatenate([v.object_points for v in views])
    img = np.concatenate([v.image_points for v in views]).ravel()
    row_view = np.concatenate(
        [np.repeat(which, 2), np.repeat(np.arange(n), 3), np.repeat(np.arange(n), 3)]
    )

    def residuals(p: np.ndarray) -> np.ndarray:
        X, Z = X0 @ _exp(p[:6]), Z0 @ _exp(p[6:12])
        d = p[12:].reshape(n, 6)
        corr = np.tile(np.eye(4), (n, 1, 1))
        corr[:, :3, :3] = Rotation.from_rotvec(d[:, :3]).as_matrix()
        corr[:, :3, 3] = d[:, 3:]
        cam_T_board = _inv(X)[None] @ np.linalg.inv(A @ corr) @ Z[None]
        R, t = cam_T_board[which, :3, :3], cam_T_board[which, :3, 3]
        px = fisheye.project(np.einsum("nij,nj->ni", R, obj) + t, K, D).ravel()
        return np.concatenate([(px - img) / sigma_px, (d[:, :3] / sigma_rad).ravel(),
                               (d[:, 3:] / sigma_m).ravel()])  # fmt: skip

    def jacobian(p: np.ndarray) -> np.ndarray:
        # central differences; view i's correction moves only view i's rows, so one
        # evaluation moves the same component of every view's correction
        jac = np.zeros((len(row_view), len(p)))
        for c in range(12):
            e = np.zeros_like(p)
            e[c] = 1e-7
            jac[:, c] = (residuals(p + e) - residuals(p - e)) / 2e-7
        rows = np.arange(len(row_view))
        for c in range(6):
            e = np.zeros_like(p)
            e[12 + c :: 6] = 1e-7
            jac[rows, 12 + 6 * row_view + c] = (residuals(p + e) - residuals(p - e)) / 2e-7
        return jac

    # Levenberg-Marquardt (MINPACK): outlying views are dropped by the caller, not down-weighted
    sol = least_squares(residuals, np.zeros(12 + 6 * n), jac=jacobian, method="lm", max_nfev=100)
    return X0 @ _exp(sol.x[:6]), Z0 @ _exp(sol.x[6:12])


def board_scale(views: list[HandEyeView], R_X: np.ndarray) -> float:
    """Tracker metres per board metre, from the views' relative motions.

    For views i, j the wrist moves by C = A_j^-1 A_i (tracker, metres) while the camera moves
    by D = B_j B_i^-1 (board, in units of the given square size); C X = X D. With X's
    rotation known (the scale does not change it), the translation part
    (R_C - I) t_X - s R_X t_D = -t_C is linear in t_X and the scale s, which is 1 when the
    board's square size is right.
    """
    A = np.array([v.reference_T_tracker for v in views])
    B = np.array([v.camera_T_board for v in views])
    i, j = np.triu_indices(len(views), 1)
    C = np.linalg.inv(A[j]) @ A[i]
    D = B[j] @ np.linalg.inv(B[i])
    M = np.zeros((len(i), 3, 4))
    M[:, :, :3] = C[:, :3, :3] - np.eye(3)
    M[:, :, 3] = -np.einsum("ij,nj->ni", R_X, D[:, :3, 3])
    sol = np.linalg.lstsq(M.reshape(-1, 4), -C[:, :3, 3].reshape(-1), rcond=None)[0]
    return float(sol[3])


def _rotation_spread(views: list[HandEyeView]) -> float:
    """Smallest spread (deg) of the wrist's orientation about any axis: 0 for one-axis motion."""
    R = Rotation.from_matrix([v.reference_T_tracker[:3, :3] for v in views])
    rv = (R.mean().inv() * R).as_rotvec()
    return float(
        np.degrees(np.linalg.svd(rv - rv.mean(0), compute_uv=False)[-1] / np.sqrt(len(rv)))
    )


@dataclass(frozen=True)
class HandEyeConfig:
    """Outlier and agreement thresholds."""

    min_views: int = 8
    min_rotation_spread_deg: float = 5.0
    tracker_sigma_m: float = 0.0005  # expected tracker noise (per axis), weighs trackers
    tracker_sigma_deg: float = 0.1  # against images in the joint refinement
    outlier_factor: float = 3.0  # views whose residual exceeds this times the median ...
    outlier_floor_mm: float = 3.0  # ... and this: dropped once
    cross_check_deg: float = 0.5  # warn when OpenCV's methods disagree more than this
    cross_check_mm: float = 5.0
    max_scale_error: float = 0.02  # warn when board and tracker disagree on scale by more


def solve_hand_eye(
    views: list[HandEyeView], K: np.ndarray, D: np.ndarray, config: HandEyeConfig | None = None
) -> HandEyeResult:
    """tracker_T_camera and reference_T_board from views, with residuals and cross-checks."""
    cfg = config or HandEyeConfig()
    if len(views) < cfg.min_views:
        raise CalibrationError(
            f"only {len(views)} usable views with a tracker pose (need {cfg.min_views}); move "
            "the wrist slowly around the board and hold it still at each viewpoint"
        )
    spread = _rotation_spread(views)
    if spread < cfg.min_rotation_spread_deg:
        raise CalibrationError(
            f"the wrist turned about one axis only (spread {spread:.1f} deg about the least "
            "turned axis); tilt and turn it in several directions around the board"
        )
    rejected: list[dict[str, str]] = []
    # image noise as the board poses showed it; tracker noise as configured
    sigma_px = max(float(np.sqrt(np.mean([v.pnp_rms_px**2 for v in views]))), 0.05)
    sigma = (sigma_px, cfg.tracker_sigma_m, np.deg2rad(cfg.tracker_sigma_deg))
    X, Z = _robot_world(views, ROBOT_WORLD_METHODS["shah"])
    X, Z = _refine(views, X, Z, K, D, sigma)
    mm, _ = _residuals(views, X, Z)
    limit = max(cfg.outlier_factor * float(np.median(mm)), cfg.outlier_floor_mm)
    if (mm > limit).any() and (mm <= limit).sum() >= cfg.min_views:
        rejected = [
            {"view": v.name, "reason": f"outlier: {e:.1f} mm residual"}
            for v, e in zip(views, mm, strict=True)
            if e > limit
        ]
        views = [v for v, e in zip(views, mm, strict=True) if e <= limit]
        X, Z = _refine(views, *_robot_world(views, ROBOT_WORLD_METHODS["shah"]), K, D, sigma)
    mm, deg = _residuals(views, X, Z)
    errors = _reprojection(views, X, Z, K, D)
    reproj = [float(np.sqrt(np.mean(np.sum(r**2, 1)))) for r in errors]
    result = HandEyeResult(
        X, Z, mm, deg, np.array(reproj), [v.name for v in views], rejected=rejected
    )
    result.corners = [(v.image_points, r) for v, r in zip(views, errors, strict=True)]
    checks = {
        f"calibrateRobotWorldHandEye/{k}": _robot_world(views, m)[0]
        for k, m in ROBOT_WORLD_METHODS.items()
    }
    checks.update(
        {f"calibrateHandEye/{k}": _hand_eye(views, m) for k, m in HAND_EYE_METHODS.items()}
    )
    for name, Xm in checks.items():
        d_deg, d_mm = difference(X, Xm)
        result.cross_checks[name] = {
            "rotation_deg": round(d_deg, 4),
            "translation_mm": round(d_mm, 3),
        }
    far = [
        n
        for n, c in result.cross_checks.items()
        if c["rotation_deg"] > cfg.cross_check_deg or c["translation_mm"] > cfg.cross_check_mm
    ]
    result.board_scale = scale = board_scale(views, X[:3, :3])
    if abs(scale - 1.0) > cfg.max_scale_error:
        result.warnings.append(
            f"the board's scale and the tracker's metric motion disagree by "
            f"{100 * (scale - 1):+.1f}%: the camera moved {scale:.3f} times as far by the "
            f"trackers as by the board, so the translation is off by as much. Is --square "
            f"(and --marker) right? The motion says the squares are {scale:.3f} times the "
            "given size"
        )
    if len(far) > len(checks) // 2:
        result.warnings.append(
            f"OpenCV's closed-form solutions disagree with the refined one ({', '.join(far)}): "
            "the views may be too few or too alike; record more viewpoints"
        )
    return result


def wrist_transforms(
    tracker_T_camera: np.ndarray, ee_T_camera: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(wrist_T_tracker, wrist_T_camera) with the wrist frame put where the robot's EE is."""
    wrist_T_camera = np.asarray(ee_T_camera, dtype=float)
    return wrist_T_camera @ _inv(tracker_T_camera), wrist_T_camera.copy()


def load_transform(path: Path, key: str = "ee_T_camera") -> np.ndarray:
    """A 4x4 rigid transform from JSON or TOML: a bare 4x4 array or a `key` entry."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError(f"{path}: no such file") from None
    except OSError as e:
        raise CalibrationError(f"{path}: cannot read it ({e.strerror})") from None
    except UnicodeDecodeError:
        raise CalibrationError(
            f"{path}: not a text file; give a JSON or TOML file with the 4x4 {key}"
        ) from None
    try:
        if path.suffix.lower() == ".toml":
            doc: Any = tomllib.loads(text)
        else:
            doc = json.loads(text)
    except ValueError as e:
        raise CalibrationError(
            f"{path}: not valid {path.suffix[1:].upper() or 'JSON'} ({e})"
        ) from None
    if isinstance(doc, dict):
        if key not in doc:
            raise CalibrationError(f"{path}: no '{key}' entry; give the 4x4 matrix as {key}")
        doc = doc[key]
    try:
        m = np.asarray(doc, dtype=float)
    except (TypeError, ValueError):
        m = np.zeros(0)
    if m.shape != (4, 4):
        raise CalibrationError(f"{path}: {key} must be a 4x4 matrix, got shape {m.shape}")
    R = m[:3, :3]
    if not (
        np.allclose(R @ R.T, np.eye(3), atol=1e-5)
        and np.isclose(np.linalg.det(R), 1.0, atol=1e-5)
        and np.allclose(m[3], [0, 0, 0, 1])
    ):
        raise CalibrationError(f"{path}: {key} is not a rigid transform (rotation, last row)")
    return m
