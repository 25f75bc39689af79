"""Blur limits that hold at any resolution, on real photos made by others (shared/data/
calibration, next to the repository): the 24 fisheye chessboard photos and the same photos
resized by 2.4 (1920x1207, a full-resolution sensor) and by 0.6 calibrate with the default
limits, keep the same views and scale the focal length by the same factor. OpenCV's own
`findChessboardCorners` is the peer for "no board"."""

import contextlib
import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from uvta.calibration.cli import main

PHOTOS = (
    Path(__file__).resolve().parents[2].parent
    / "shared"
    / "data"
    / "calibration"
    / "fisheye_chessboard_800x503"
)
pytestmark = pytest.mark.skipif(
    not PHOTOS.is_dir(), reason=f"the shared calibration photos ({PHOTOS}) are not beside the repo"
)
SCALES = (1.0, 2.4, 0.6)
PEER_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
PATTERNS = ((8, 6), (6, 8))  # 9 x 7 squares, either way up


def resized_copies(src: Path, dst: Path, scale: float) -> Path:
    """The photos of `src` resized by `scale` into `dst` (area averaging down, cubic up)."""
    dst.mkdir()
    how = cv2.INTER_AREA if scale < 1 else cv2.INTER_CUBIC
    for p in sorted(src.glob("*.png")):
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(dst / p.name), cv2.resize(img, None, fx=scale, fy=scale, interpolation=how))
    return dst


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[float, tuple[Path, dict]]:
    """scale -> (the folder, the intrinsics JSON) of a default run of uvta-calibrate."""
    out: dict[float, tuple[Path, dict]] = {}
    for scale in SCALES:
        work = tmp_path_factory.mktemp(f"x{scale:g}")
        folder = PHOTOS if scale == 1.0 else resized_copies(PHOTOS, work / "photos", scale)
        args = ["--rig-calibration", str(work / "rig.json"), "intrinsics", "--images"]
        args += [str(folder), "--pattern", "chessboard", "--squares-x", "9", "--squares-y", "7"]
        args += ["--out", str(work / "intrinsics.json")]
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            assert main(args) == 0, (scale, err.getvalue())
        out[scale] = folder, json.loads((work / "intrinsics.json").read_text())
    return out


def used(doc: dict) -> set[str]:
    return {v["view"] for v in doc["per_view"]}


def test_the_same_views_are_kept_at_every_resolution(runs: dict) -> None:
    base = used(runs[1.0][1])
    assert len(base) >= 20
    for scale in SCALES[1:]:
        doc = runs[scale][1]
        assert len(base ^ used(doc)) <= 1, (scale, base ^ used(doc), doc["rejected"])


def test_the_focal_length_scales_with_the_image(runs: dict) -> None:
    K1 = np.array(runs[1.0][1]["K"])
    for scale in SCALES[1:]:
        doc = runs[scale][1]
        w, h = doc["image_size"]
        K = np.array(doc["K"])
        # the factor of each axis as resized (503 * 2.4 rounds to 1207)
        assert abs(K[0, 0] / (K1[0, 0] * w / 800) - 1) < 0.005, (scale, K[0, 0], K1[0, 0])
        assert abs(K[1, 1] / (K1[1, 1] * h / 503) - 1) < 0.005, (scale, K[1, 1], K1[1, 1])


def test_no_board_only_where_opencvs_detector_finds_none(runs: dict) -> None:
    found_by_peer = 0
    for scale, (folder, doc) in runs.items():
        no_board = {r["view"] for r in doc["rejected"] if r["reason"] == "no board"}
        for p in sorted(folder.glob("*.png")):
            grey = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if any(cv2.findChessboardCorners(grey, pat, flags=PEER_FLAGS)[0] for pat in PATTERNS):
                found_by_peer += 1
                assert p.name not in no_board, (scale, p.name)
    assert found_by_peer >= 60  # the peer finds the board in most of the 72 photos
