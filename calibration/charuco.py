"""The ChArUco board: its description, detection in one image, and view quality checks.

OpenCV 5.x: `CharucoDetector.detectBoard` replaces `interpolateCornersCharuco`, and
`calibrateCameraCharuco` is gone; the board's own `matchImagePoints` pairs the detected
corners with board points (it returns (N, 3) on 5.x but (N, 1, 3) on 4.x: reshape always).
Corners are interpolated from the neighbouring markers by local homographies, so no camera
model is needed and the fisheye lens does not get in the way.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from uvta.calibration.sharpness import Sharpness, SharpnessLimits, measure, why_blurred
from uvta.rig_calibration import CalibrationError

#: Dictionaries tried when the named one finds no marker, to tell the user which it is.
COMMON_DICTIONARIES = (
    "DICT_4X4_50",
    "DICT_4X4_100",
    "DICT_5X5_50",
    "DICT_5X5_100",
    "DICT_6X6_50",
    "DICT_6X6_250",
    "DICT_7X7_50",
    "DICT_ARUCO_ORIGINAL",
)


@dataclass(frozen=True)
class BoardSpec:
    """A printed ChArUco board: squares, sizes (m) and marker dictionary."""

    squares_x: int = 7  # 7x5 squares of 50 mm: 35 x 25 cm, fits A3 paper with a margin
    squares_y: int = 5
    square: float = 0.05
    marker: float = 0.037
    dictionary: str = "DICT_4X4_50"  # big cells: readable by a 640x480 fisheye at 0.35 m

    def __post_init__(self) -> None:
        if self.squares_x < 2 or self.squares_y < 2:
            raise CalibrationError(
                f"board {self.squares_x}x{self.squares_y}: needs at least 2x2 squares; "
                "check --squares-x/--squares-y"
            )
        if not 0 < self.marker < self.square:
            raise CalibrationError(
                f"--marker {self.marker} m must be positive and smaller than --square "
                f"{self.square} m"
            )
        dictionary_id(self.dictionary)  # fail early on a misspelt name

    @property
    def n_corners(self) -> int:
        """Inner chessboard corners of the board."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    @property
    def size_m(self) -> tuple[float, float]:
        """Board width and height (m)."""
        return self.squares_x * self.square, self.squares_y * self.square

    def board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board object."""
        d = cv2.aruco.getPredefinedDictionary(dictionary_id(self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square, self.marker, d)

    def corners(self) -> np.ndarray:
        """Board-frame (x right, y down, z into the board) positions of all corners (N, 3)."""
        return np.asarray(self.board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def describe(self) -> str:
        """Short human description, for messages."""
        return (
            f"{self.squares_x}x{self.squares_y} squares of {self.square * 1000:g} mm, "
            f"{self.dictionary}"
        )

    def to_dict(self) -> dict[str, object]:
        """Plain dict for JSON."""
        return asdict(self)


def dictionary_id(name: str) -> int:
    """The OpenCV constant of a dictionary name such as DICT_5X5_100."""
    value = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(value, int):
        raise CalibrationError(
            f"--dictionary {name!r}: not an OpenCV ArUco dictionary; use e.g. "
            + ", ".join(COMMON_DICTIONARIES[:4])
        )
    return value


@dataclass
class Detection:
    """ChArUco corners found in one image; `reason` says why a view is unusable."""

    name: str
    image_size: tuple[int, int]  # (width, height)
    ids: np.ndarray  # (N,) corner ids
    image_points: np.ndarray  # (N, 2) px
    object_points: np.ndarray  # (N, 3) m, board frame
    markers: int  # ArUco markers found
    sharpness: Sharpness = field(default_factory=Sharpness.unmeasured)  # blur measure
    reason: str = ""  # empty when usable

    @property
    def usable(self) -> bool:
        """Whether the view passed every check."""
        return not self.reason


@dataclass(frozen=True)
class DetectionConfig:
    """Thresholds of the per-view checks."""

    min_corner_fraction: float = 0.4  # fewer corners than this share of the board: partial
    min_corners: int = 8  # and never fewer than this
    # blurred (motion or focus): edges wide for the squares, or for the set (see sharpness)
    sharpness: SharpnessLimits = field(default_factory=SharpnessLimits)


class BoardDetector:
    """Finds one board in images and judges each view."""

    kind = "ChArUco board"

    def __init__(self, spec: BoardSpec, config: DetectionConfig | None = None) -> None:
        self.spec = spec
        self.config = config or DetectionConfig()
        self._board = spec.board()
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE  # ChArUco refines itself
        self._detector = cv2.aruco.CharucoDetector(
            self._board, cv2.aruco.CharucoParameters(), params
        )

    def detect(self, image: np.ndarray, name: str = "") -> Detection:
        """Detect the board in a BGR or grey image and check the view."""
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        size = (grey.shape[1], grey.shape[0])
        cc, ci, mc, _ = self._detector.detectBoard(grey)
        markers = 0 if mc is None else len(mc)
        if cc is None or ci is None or len(cc) == 0:
            empty = Detection(name, size, np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 3)), 0)
            empty.markers = markers
            empty.reason = "no board" if markers == 0 else f"{markers} markers but no corners"
            return empty
        obj, img = self._board.matchImagePoints(cc, ci)
        det = Detection(
            name,
            size,
            np.asarray(ci, dtype=int).reshape(-1),
            np.asarray(img, dtype=np.float64).reshape(-1, 2),
            np.asarray(obj, dtype=np.float64).reshape(-1, 3),
            markers,
        )
        det.sharpness = measure(grey, det.ids, det.image_points, self.spec.squares_x - 1)
        det.reason = self._judge(det)
        return det

    def _judge(self, det: Detection) -> str:
        cfg = self.config
        need = max(cfg.min_corners, int(np.ceil(cfg.min_corner_fraction * self.spec.n_corners)))
        if len(det.ids) < need:
            return f"partial: {len(det.ids)} of {self.spec.n_corners} corners (need {need})"
        return why_blurred(det.sharpness, None, cfg.sharpness)  # against the set: views.judge_set


def guess_dictionary(image: np.ndarray, exclude: str) -> str | None:
    """The common dictionary whose markers show up in `image`, if another than `exclude`."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    best, best_n = None, 0
    for name in COMMON_DICTIONARIES:
        if name == exclude:
            continue
        d = cv2.aruco.getPredefinedDictionary(dictionary_id(name))
        _, ids, _ = cv2.aruco.ArucoDetector(d).detectMarkers(grey)
        n = 0 if ids is None else len(ids)
        if n > best_n:
            best, best_n = name, n
    return best if best_n >= 2 else None
