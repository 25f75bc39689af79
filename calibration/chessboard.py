"""A plain chessboard: its description and detection in one image, with sub-pixel corners.

`--squares-x 9 --squares-y 7` is a board of 9 x 7 squares, 8 x 6 inner corners. The board
is looked for in both orientations (8 x 6 and 6 x 8 inner corners), so the flags need not
match how it was held. OpenCV's classic detector (adaptive threshold, then `cornerSubPix`
in a window scaled to the squares' size in the image) finds a strongly distorted fisheye
board where the sector-based `findChessboardCornersSB` often does not, and is fast; the
latter is the fallback. A chessboard has no markers, so a view must show the whole board.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from uvta.calibration.charuco import Detection, DetectionConfig
from uvta.calibration.sharpness import measure, why_blurred
from uvta.rig_calibration import CalibrationError

FULL_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
# FAST_CHECK turns an image without a board away in ~30 ms instead of ~0.5 s
CLASSIC_FLAGS = FULL_FLAGS | cv2.CALIB_CB_FAST_CHECK
SB_FLAGS = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY  # EXHAUSTIVE: 3 s a miss
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001)


@dataclass(frozen=True)
class ChessboardSpec:
    """A printed chessboard: squares across and down, square side (m)."""

    squares_x: int = 9
    squares_y: int = 7
    square: float = 0.025

    def __post_init__(self) -> None:
        if self.squares_x < 3 or self.squares_y < 3:
            raise CalibrationError(
                f"chessboard {self.squares_x}x{self.squares_y}: needs at least 3x3 squares; "
                "check --squares-x/--squares-y (squares, not inner corners)"
            )
        if not self.square > 0:
            raise CalibrationError(f"--square {self.square} m must be positive")

    @property
    def n_corners(self) -> int:
        """Inner corners of the board."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    def corners(self, cols: int | None = None) -> np.ndarray:
        """Board-frame corners (N, 3), row by row, `cols` inner corners a row (default x)."""
        cols = cols or self.squares_x - 1
        rows = self.n_corners // cols
        grid = np.mgrid[0:rows, 0:cols].reshape(2, -1).T[:, ::-1].astype(float)
        return np.c_[grid * self.square, np.zeros(len(grid))]

    def describe(self) -> str:
        """Short human description, for messages."""
        return (
            f"chessboard of {self.squares_x}x{self.squares_y} squares "
            f"({self.squares_x - 1}x{self.squares_y - 1} inner corners)"
        )

    def to_dict(self) -> dict[str, object]:
        """Plain dict for JSON."""
        return {"pattern": "chessboard", **asdict(self)}


class ChessboardDetector:
    """Finds one chessboard in images and judges each view (blur; the board is all or none)."""

    kind = "chessboard"

    def __init__(self, spec: ChessboardSpec, config: DetectionConfig | None = None) -> None:
        self.spec = spec
        self.config = config or DetectionConfig()
        a, b = spec.squares_x - 1, spec.squares_y - 1
        self._patterns = [(a, b)] if a == b else [(a, b), (b, a)]

    def _find(self, grey: np.ndarray) -> tuple[tuple[int, int], np.ndarray] | None:
        for pattern in self._patterns:
            ok, c = cv2.findChessboardCorners(grey, pattern, flags=CLASSIC_FLAGS)
            if ok:
                return pattern, self._subpix(grey, c.reshape(-1, 2), pattern)
        # both detectors find the board turned either way; the second pattern above only
        # spares the classic one a miss, while the slow ones try one. FAST_CHECK misses
        # some boards (large, soft squares at high resolution) the full search finds.
        pattern = self._patterns[0]
        ok, c = cv2.findChessboardCorners(grey, pattern, flags=FULL_FLAGS)
        if ok:
            return pattern, self._subpix(grey, c.reshape(-1, 2), pattern)
        ok, c = cv2.findChessboardCornersSB(grey, pattern, flags=SB_FLAGS)
        if ok:
            return pattern, c.reshape(-1, 2).astype(np.float64)  # already sub-pixel
        return None

    @staticmethod
    def _subpix(grey: np.ndarray, c: np.ndarray, pattern: tuple[int, int]) -> np.ndarray:
        # a window up to half the smallest corner spacing: wider would reach the next corner
        grid = c.reshape(pattern[1], pattern[0], 2)
        gaps = np.r_[
            np.linalg.norm(np.diff(grid, axis=1), axis=2).ravel(),
            np.linalg.norm(np.diff(grid, axis=0), axis=2).ravel(),
        ]
        half = int(np.clip(np.floor(0.5 * gaps.min()), 2, 11))
        pts = c.reshape(-1, 1, 2).astype(np.float32)
        cv2.cornerSubPix(grey, pts, (half, half), (-1, -1), SUBPIX_CRITERIA)
        return pts.reshape(-1, 2).astype(np.float64)

    def detect(self, image: np.ndarray, name: str = "") -> Detection:
        """Detect the board in a BGR or grey image and check the view."""
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        size = (grey.shape[1], grey.shape[0])
        found = self._find(grey)
        if found is None:
            empty = Detection(name, size, np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 3)), 0)
            empty.reason = "no board"
            return empty
        (cols, _), img = found
        ids = np.arange(len(img))
        det = Detection(name, size, ids, img, self.spec.corners(cols), 0)
        det.sharpness = measure(grey, ids, img, cols)
        det.reason = why_blurred(det.sharpness, None, self.config.sharpness)
        return det
