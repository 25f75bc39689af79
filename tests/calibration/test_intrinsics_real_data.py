"""uvta-calibrate intrinsics on real data made by others (shared/data/calibration, next to the
repository): OpenCV's own fisheye test corners with the values its test expects, and 24 real
fisheye chessboard photos with the image_pipeline authors' calibration of them."""

import contextlib
import io
import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.optimize import least_squares

from uvta.calibration.chessboard import ChessboardDetector, ChessboardSpec
from uvta.calibration.cli import main

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "calibration"
OPENCV_SET = SHARED / "opencv_fisheye_1280x800"
PHOTOS = SHARED / "fisheye_chessboard_800x503"
pytestmark = pytest.mark.skipif(
    not (OPENCV_SET.is_dir() and PHOTOS.is_dir()),
    reason=f"the shared calibration data ({SHARED}) is not next to the repository",
)

# modules/calib3d/test/test_fisheye.cpp, fisheyeTest.Calibration (see SOURCE.txt)
OPENCV_K = np.array(
    [[558.478087865323, 0, 620.458515360843], [0, 560.506767351568, 381.939424848348], [0, 0, 1]]
)
OPENCV_D = np.array(
    [-0.0014613319981768, -0.00329861110580401, 0.00605760088590183, -0.00374209380722371]
)
OPENCV_RMS = 0.263782587133546


def run_cli(tmp: Path, args: list[str], capsys: pytest.CaptureFixture) -> tuple[dict, str]:
    out = tmp / "intrinsics.json"
    rc = main(["--rig-calibration", str(tmp / "rig.json"), "intrinsics", *args, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    return json.loads(out.read_text()), err


def assert_close_to(doc: dict, K_ref: np.ndarray) -> None:
    K = np.array(doc["K"])
    assert abs(K[0, 0] / K_ref[0, 0] - 1) < 0.0005 and abs(K[1, 1] / K_ref[1, 1] - 1) < 0.0005
    assert np.abs(K[:2, 2] - K_ref[:2, 2]).max() < 0.1


def storage_nodes(name: str) -> list[np.ndarray]:
    """The numbers of each top-level node of a FileStorage file of the OpenCV set."""
    fs = cv2.FileStorage(str(OPENCV_SET / name), cv2.FILE_STORAGE_READ)
    root = fs.root()
    return [
        np.array([root.getNode(k).at(i).real() for i in range(root.getNode(k).size())])
        for k in root.keys()  # noqa: SIM118 (a cv2.FileNode)
    ]


def test_opencv_test_corners_give_opencvs_expected_result_untouched(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    args = ["--points", str(OPENCV_SET / "left.xml"), "--object-points"]
    args += [str(OPENCV_SET / "object.xml"), "--image-size", "1280x800"]
    doc, _ = run_cli(tmp_path, args, capsys)
    assert_close_to(doc, OPENCV_K)
    assert np.abs(np.array(doc["D"]) - OPENCV_D).max() < 1e-5
    # the clean set: no corner dropped, no view rejected, OpenCV's least-squares optimum
    assert doc["corners_dropped"] == 0 and doc["rejected"] == [] and doc["views_used"] == 34
    assert abs(doc["rms_px"] - OPENCV_RMS) < 1e-6
    assert doc["robust_rms_px"] >= doc["rms_px"] - 1e-9
    assert 0.2 < doc["held_out"]["rms_px"] < 0.4 and doc["held_out"]["folds"] == 4


def test_points_as_json_with_gross_errors_give_opencvs_result_without_them(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    # the same corners as a JSON file, 12 of them moved 6-15 px: a detector's mistakes
    rng = np.random.default_rng(3)
    views, clean_obj, clean_img = [], [], []
    for i, (img, obj) in enumerate(
        zip(storage_nodes("left.xml"), storage_nodes("object.xml"), strict=True)
    ):
        img, obj = img.reshape(-1, 2), obj.reshape(-1, 3)
        keep = np.ones(len(img), bool)
        if i % 3 == 0:
            k = rng.integers(len(img))
            img[k] += rng.uniform(6, 15) * np.array([np.cos(i), np.sin(i)])
            keep[k] = False
        views.append({"name": f"v{i}", "image_points": img.tolist(), "object_points": obj.tolist()})
        clean_obj.append(obj[keep].reshape(-1, 1, 3))
        clean_img.append(img[keep].reshape(-1, 1, 2))
    path = tmp_path / "corners.json"
    path.write_text(json.dumps({"image_size": [1280, 800], "views": views}))
    doc, _ = run_cli(tmp_path, ["--points", str(path)], capsys)
    # the peer: OpenCV (its own test's flags) on the corners without the moved ones
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    rms, K_ref, *_ = cv2.fisheye.calibrate(
        clean_obj, clean_img, (1280, 800), None, None, flags=flags, criteria=(3, 30, 1e-10)
    )
    assert doc["corners_dropped"] == 12
    K = np.array(doc["K"])
    assert abs(K[0, 0] / K_ref[0, 0] - 1) < 1e-5 and abs(K[1, 1] / K_ref[1, 1] - 1) < 1e-5
    assert np.abs(K[:2, 2] - K_ref[:2, 2]).max() < 1e-3
    assert abs(doc["rms_px"] - rms) < 1e-5
    assert doc["robust_rms_px"] > doc["rms_px"] + 0.1  # both reported: with and without them
    assert_close_to(doc, OPENCV_K)


def _authors_K() -> np.ndarray:
    text = (PHOTOS / "ost.yaml").read_text()
    block = text.split("camera_matrix:")[1].split("distortion_model")[0]
    data = re.search(r"data:\s*\[([^\]]*)\]", block)
    assert data is not None
    return np.array([float(x) for x in data.group(1).split(",")]).reshape(3, 3)


def _opencv_held_out(obj: np.ndarray, views: list[np.ndarray], folds: int) -> float:
    """OpenCV's k-fold held-out rms on the same folds: cv2.fisheye.calibrate on the other
    views, then each held-out view's pose alone (pixel errors through
    cv2.fisheye.projectPoints, from cv2.fisheye.solvePnP)."""
    flags = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
    which = np.arange(len(views)) % folds
    o = obj.reshape(-1, 1, 3)
    sq, n = 0.0, 0
    for f in range(folds):
        train = [views[i].reshape(-1, 1, 2) for i in np.flatnonzero(which != f)]
        _, K, D, _, _ = cv2.fisheye.calibrate(
            [o] * len(train), train, (800, 503), None, None, flags=flags, criteria=(3, 30, 1e-10)
        )
        for i in np.flatnonzero(which == f):
            _, r, t = cv2.fisheye.solvePnP(o, views[i].reshape(-1, 1, 2), K, D)

            def err(p: np.ndarray, i: int = i, K: np.ndarray = K, D: np.ndarray = D) -> np.ndarray:
                px, _ = cv2.fisheye.projectPoints(o, p[:3], p[3:], K, D)
                return (px.reshape(-1, 2) - views[i]).ravel()

            e = least_squares(err, np.r_[np.ravel(r), np.ravel(t)], method="lm").fun
            sq += float(np.sum(e**2))
            n += len(views[i])
    return float(np.sqrt(sq / n))


@pytest.fixture(scope="module")
def photo_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, str]:
    """The 24 photos and two files that are not images, through the command line."""
    folder = tmp_path_factory.mktemp("photos")
    for p in sorted(PHOTOS.glob("*.png")):
        shutil.copy(p, folder)
    (folder / "left-0024.png").write_text(
        "version https://git-lfs.github.com/spec/v1\noid sha256:0123\nsize 99\n"
    )
    (folder / "notes.jpg").write_text("board held by Sam, lights on\n")
    rig, out = folder.parent / "rig.json", folder.parent / "photos.json"
    err = io.StringIO()  # capsys is per test; this run is shared by several
    args = ["--rig-calibration", str(rig), "intrinsics", "--images", str(folder)]
    args += ["--pattern", "chessboard", "--squares-x", "9", "--squares-y", "7"]
    args += ["--out", str(out)]  # the default limits: sharpness is judged against the set
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        assert main(args) == 0, err.getvalue()
    return json.loads(out.read_text()), err.getvalue()


def test_real_photos_give_the_authors_focal_length(photo_run: tuple[dict, str]) -> None:
    doc, _ = photo_run
    K, ref = np.array(doc["K"]), _authors_K()
    assert doc["views_used"] == 24
    assert abs(K[0, 0] / ref[0, 0] - 1) < 0.005, (K[0, 0], ref[0, 0])
    assert abs(K[1, 1] / ref[1, 1] - 1) < 0.005, (K[1, 1], ref[1, 1])


def test_real_photos_held_out_error_matches_opencvs_on_the_same_folds(
    photo_run: tuple[dict, str],
) -> None:
    doc, _ = photo_run
    spec = ChessboardSpec(9, 7, 0.025)
    det = ChessboardDetector(spec)
    names = [v["view"] for v in doc["per_view"]]
    views = [
        det.detect(cv2.imread(str(PHOTOS / n), cv2.IMREAD_GRAYSCALE)).image_points for n in names
    ]
    theirs = _opencv_held_out(spec.corners(), views, doc["held_out"]["folds"])
    ours = doc["held_out"]["rms_px"]
    assert abs(ours / theirs - 1) < 0.10, (ours, theirs)


def test_files_that_are_not_images_are_named_once_each(photo_run: tuple[dict, str]) -> None:
    _, err = photo_run
    assert err.count("left-0024.png") == 1 and "Git LFS pointer" in err
    assert err.count("notes.jpg") == 1 and "text, not an image" in err


def test_chessboard_is_found_in_either_orientation() -> None:
    img = cv2.imread(str(PHOTOS / "left-0000.png"), cv2.IMREAD_GRAYSCALE)
    a = ChessboardDetector(ChessboardSpec(9, 7, 0.025)).detect(img)
    b = ChessboardDetector(ChessboardSpec(7, 9, 0.025)).detect(img)
    assert len(a.ids) == len(b.ids) == 48
    # the same corners, perhaps numbered along the other side of the board
    gap = np.linalg.norm(a.image_points[:, None] - b.image_points[None], axis=2).min(axis=1)
    assert gap.max() < 1e-3
