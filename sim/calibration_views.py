"""Simulated calibration data with known ground truth: ChArUco views through the fisheye lens.

The board is drawn by ray casting: every (supersampled) pixel's ray through the Kannala-Brandt
model (`FisheyeIntrinsics.default`, the lens the simulated camera has) meets the board plane,
and the board texture from OpenCV's own `generateImage` is sampled there. Optics blur,
sensor noise and vignetting follow, plus deliberately blurred and partial views that the
checks must reject. `uvta.sim.calibration_episode` writes the same kind of views as a calibration
episode (MCAP, the topics and messages `uvta-capture` writes) with the board fixed on the
table and the wrist moving around it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from uvta.calibration import fisheye
from uvta.calibration.charuco import BoardSpec, Detection
from uvta.sim.fisheye_render import FisheyeIntrinsics

_PAPER, _INK, _TABLE = 225.0, 30.0, 105.0  # grey levels
_MARGIN_SQUARES = 0.5  # white paper around the printed board


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transform from a rotation matrix and a translation."""
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = R, t
    return m


class BoardRenderer:
    """Draws one ChArUco board seen by a fisheye camera."""

    def __init__(
        self,
        spec: BoardSpec,
        intrinsics: FisheyeIntrinsics,
        supersample: int = 2,
        px_per_square: int = 48,
    ) -> None:
        self.spec, self.intrinsics, self.ss = spec, intrinsics, supersample
        self.pps = px_per_square
        margin = round(_MARGIN_SQUARES * px_per_square)
        size = (
            spec.squares_x * px_per_square + 2 * margin,
            spec.squares_y * px_per_square + 2 * margin,
        )
        tex = spec.board().generateImage(size, marginSize=margin, borderBits=1)
        self._texture = (_INK + (_PAPER - _INK) * (tex.astype(np.float32) / 255.0)).astype(
            np.float32
        )
        self._margin = margin
        w, h = intrinsics.width * supersample, intrinsics.height * supersample
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        px = np.stack([(u + 0.5) / supersample - 0.5, (v + 0.5) / supersample - 0.5], axis=-1)
        rays = fisheye.rays(px, intrinsics.K, intrinsics.D)
        self._inside = np.isfinite(rays[..., 2])
        self._rays = np.nan_to_num(rays).astype(np.float32).transpose(2, 0, 1).copy()
        r90 = intrinsics.radius_at(np.pi / 2)
        vv, uu = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width].astype(np.float32)
        r = np.hypot(uu - intrinsics.K[0, 2], vv - intrinsics.K[1, 2])
        self._vignette = np.clip(1.0 - 0.35 * (r / r90) ** 2, 0.2, 1.0)

    def render(
        self,
        camera_T_board: np.ndarray,
        rng: np.random.Generator,
        blur_sigma: float = 0.6,
        noise: float = 2.0,
        motion_px: float = 0.0,
    ) -> np.ndarray:
        """The (height, width) uint8 grey image of the board at `camera_T_board`."""
        board_T_camera = np.linalg.inv(camera_T_board)
        R, o = board_T_camera[:3, :3], board_T_camera[:3, 3]
        # The ray o + s d meets z = 0 at s = -o_z / d_z; in homogeneous form its board point
        # (in texture pixels) is M d / (R_z . d) with one 3x3 M.
        scale = self.pps / self.spec.square
        off = self._margin - 0.5
        m = np.empty((3, 3))
        m[0] = -o[2] * scale * R[0] + (o[0] * scale + off) * R[2]
        m[1] = -o[2] * scale * R[1] + (o[1] * scale + off) * R[2]
        m[2] = R[2]
        rx, ry, rz = self._rays
        x, y, z = (float(a) * rx + float(b) * ry + float(c) * rz for a, b, c in m)
        with np.errstate(divide="ignore", invalid="ignore"):
            map_x, map_y = x / z, y / z
        miss = (z * float(-o[2]) <= 0) | ~self._inside  # behind the lens or outside the circle
        map_x[miss] = -1e4
        map_y[miss] = -1e4
        big = cv2.remap(
            self._texture,
            map_x,
            map_y,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=_TABLE,
        )
        big[~self._inside] = 0.0
        w, h = self.intrinsics.width, self.intrinsics.height
        img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA) * self._vignette
        if blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), blur_sigma)
        if motion_px > 0:
            n = max(3, round(motion_px) | 1)
            kernel = np.zeros((n, n), np.float32)
            kernel[n // 2, :] = 1.0 / n
            img = cv2.filter2D(img, -1, kernel)
        img = img + rng.normal(0.0, noise, img.shape).astype(np.float32)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    def true_corners(self, camera_T_board: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ids and exact pixels of the corners the lens sees (up to ~100 degrees off the axis)."""
        obj = self.spec.corners()
        cam = obj @ camera_T_board[:3, :3].T + camera_T_board[:3, 3]
        px = fisheye.project(cam, self.intrinsics.K, self.intrinsics.D)
        w, h = self.intrinsics.width, self.intrinsics.height
        seen = np.arctan2(np.hypot(cam[:, 0], cam[:, 1]), cam[:, 2]) < 1.75
        keep = seen & (px[:, 0] >= 0) & (px[:, 0] <= w - 1)
        keep &= (px[:, 1] >= 0) & (px[:, 1] <= h - 1)
        return np.flatnonzero(keep), px[keep]


def look_at(
    intrinsics: FisheyeIntrinsics,
    camera_in_board: np.ndarray,
    target_in_board: np.ndarray,
    pixel: np.ndarray,
    roll: float,
) -> np.ndarray:
    """camera_T_board placing the camera at a point and `target` at `pixel` of the image."""
    ray = fisheye.rays(np.asarray(pixel, float), intrinsics.K, intrinsics.D, theta_max=np.pi)
    want = target_in_board - camera_in_board
    want = want / np.linalg.norm(want)
    align, _ = Rotation.align_vectors(want[None], ray[None])
    R = Rotation.from_rotvec(roll * want) * align
    return np.linalg.inv(rigid(R.as_matrix(), camera_in_board))


@dataclass(frozen=True)
class ViewSampler:
    """Where views come from: distance (m), tilt off the board normal (rad), image cells."""

    distance: tuple[float, float] = (0.15, 0.3)
    max_tilt: float = np.deg2rad(45.0)
    max_radius: float = 0.85  # of the image circle's 90-degree radius, where targets go

    def pose(
        self,
        rng: np.random.Generator,
        spec: BoardSpec,
        intrinsics: FisheyeIntrinsics,
        cell: int | None = None,
    ) -> np.ndarray:
        """One camera_T_board; `cell` (0-8, row-major 3x3) says where the board centre lands."""
        w, h = spec.size_m
        centre = np.array([w / 2, h / 2, 0.0])
        tilt = rng.uniform(0.0, self.max_tilt)
        azimuth = rng.uniform(0, 2 * np.pi)
        dist = rng.uniform(*self.distance)
        # The printed face looks along -z of the board frame.
        direction = np.array(
            [np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)]
        )
        camera = centre + dist * direction
        target = centre + np.r_[rng.uniform(-0.2, 0.2, 2) * (w, h), 0.0]
        iw, ih = intrinsics.width, intrinsics.height
        cx, cy = intrinsics.K[0, 2], intrinsics.K[1, 2]
        rmax = self.max_radius * intrinsics.radius_at(np.pi / 2)
        if cell is None:
            px = np.array([cx, cy]) + rng.uniform(-0.3, 0.3, 2) * (iw, ih)
        else:
            col, row = cell % 3, cell // 3
            px = np.array(
                [(col + rng.uniform(0.3, 0.7)) * iw / 3, (row + rng.uniform(0.3, 0.7)) * ih / 3]
            )
        off = px - (cx, cy)
        if np.linalg.norm(off) > rmax:  # keep the board inside the image circle
            px = np.array([cx, cy]) + off * rmax / np.linalg.norm(off)
        return look_at(intrinsics, camera, target, px, rng.uniform(-np.pi, np.pi))

    def partial_pose(
        self, rng: np.random.Generator, spec: BoardSpec, intrinsics: FisheyeIntrinsics
    ) -> np.ndarray:
        """A view with most of the board outside the image."""
        w, h = spec.size_m
        camera = np.array([w / 2, h / 2, -rng.uniform(*self.distance)])
        corner = np.array([0.0, 0.0, 0.0])  # the board's first corner at the image's left edge
        px = np.array([2.0, intrinsics.K[1, 2] + rng.uniform(-20, 20)])
        return look_at(intrinsics, camera, corner, px, rng.uniform(-0.3, 0.3) + np.pi / 2)


@dataclass(frozen=True)
class SimConfig:
    """A simulated set of calibration images."""

    board: BoardSpec = field(default_factory=BoardSpec)
    width: int = 640
    height: int = 480
    views: int = 18  # good views
    blurred_views: int = 2  # views a motion blur spoils
    partial_views: int = 2  # views with the board mostly out of the image
    seed: int = 0
    blur_sigma: float = 0.6  # optics
    noise: float = 2.0  # sensor noise, grey levels
    supersample: int = 2

    def intrinsics(self) -> FisheyeIntrinsics:
        """The lens the simulated camera has (the ground truth)."""
        return FisheyeIntrinsics.default(self.width, self.height)


@dataclass
class SimViews:
    """Rendered views and what is true about them."""

    images: list[np.ndarray]  # grey uint8
    names: list[str]
    camera_T_board: list[np.ndarray]
    kind: list[str]  # "good", "blurred" or "partial"
    intrinsics: FisheyeIntrinsics


def simulate_views(config: SimConfig | None = None) -> SimViews:
    """Render the good, blurred and partial views of `config`."""
    cfg = config or SimConfig()
    rng = np.random.default_rng(cfg.seed)
    intr = cfg.intrinsics()
    renderer = BoardRenderer(cfg.board, intr, cfg.supersample)
    sampler = ViewSampler()
    out = SimViews([], [], [], [], intr)
    kinds = ["good"] * cfg.views + ["blurred"] * cfg.blurred_views + ["partial"] * cfg.partial_views
    for i, kind in enumerate(kinds):
        if kind == "partial":
            pose = sampler.partial_pose(rng, cfg.board, intr)
        else:
            cell = 4 if kind == "blurred" else (i * 4) % 9  # 4 steps visit all 9 cells
            pose = sampler.pose(rng, cfg.board, intr, cell=cell)
        motion = rng.uniform(4.0, 5.0) if kind == "blurred" else 0.0
        out.images.append(renderer.render(pose, rng, cfg.blur_sigma, cfg.noise, motion))
        out.names.append(f"view_{i:03d}_{kind}")
        out.camera_T_board.append(pose)
        out.kind.append(kind)
    return out


def write_images(
    views: SimViews, folder: Path, exts: tuple[str, ...] = ("png", "jpg")
) -> list[Path]:
    """Save the views as image files, the way a user brings them (the formats in turn)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, (name, img) in enumerate(zip(views.names, views.images, strict=True)):
        path = folder / f"{name}.{exts[i % len(exts)]}"
        if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)):
            raise OSError(f"could not write {path}")
        paths.append(path)
    return paths


def sample_poses(
    spec: BoardSpec, intrinsics: FisheyeIntrinsics, n: int, seed: int
) -> list[np.ndarray]:
    """n camera_T_board poses of good views, the board centre visiting all 9 image cells."""
    rng = np.random.default_rng(seed)
    return [ViewSampler().pose(rng, spec, intrinsics, cell=(i * 4) % 9) for i in range(n)]


def exact_detections(
    poses: list[np.ndarray],
    intrinsics: FisheyeIntrinsics,
    spec: BoardSpec,
    noise_px: float,
    seed: int,
) -> list[Detection]:
    """Detections made from the true corner pixels of views at `poses` plus Gaussian noise
    (`noise_px` per axis): the solver's accuracy apart from the detector's."""
    rng = np.random.default_rng(seed)
    intr = intrinsics
    out = []
    for i, pose in enumerate(poses):
        obj = spec.corners()
        cam = obj @ pose[:3, :3].T + pose[:3, 3]
        px = fisheye.project(cam, intr.K, intr.D)
        keep = (
            (px[:, 0] >= 0) & (px[:, 0] < intr.width) & (px[:, 1] >= 0) & (px[:, 1] < intr.height)
        )
        keep &= np.arctan2(np.hypot(cam[:, 0], cam[:, 1]), cam[:, 2]) < 1.65
        ids = np.flatnonzero(keep)
        if len(ids) < 10:
            continue
        noisy = px[ids] + rng.normal(0.0, noise_px, (len(ids), 2))
        out.append(Detection(f"pose_{i:03d}", (intr.width, intr.height), ids, noisy, obj[ids], 0))
    return out
