"""Bad input: each mistake is one line on stderr that names the problem, and nothing is written."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from uvta.calibration.cli import main
from uvta.sim.calibration_episode import SimEpisodeConfig, sim_episode
from uvta.sim.fisheye_render import FisheyeIntrinsics


def one_line_error(capsys: pytest.CaptureFixture, args: list[str], rig: Path) -> str:
    assert main(["--rig-calibration", str(rig), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert not rig.exists()
    return err[0]


def test_empty_folder(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "views").mkdir()
    err = one_line_error(
        capsys, ["intrinsics", "--images", str(tmp_path / "views")], tmp_path / "r.json"
    )
    assert "has no images" in err


def test_images_without_a_board(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rng = np.random.default_rng(0)
    (tmp_path / "views").mkdir()
    for i in range(3):
        img = cv2.GaussianBlur(rng.integers(0, 255, (480, 640), dtype=np.uint8), (0, 0), 3)
        cv2.imwrite(str(tmp_path / "views" / f"table_{i}.png"), img)
    err = one_line_error(
        capsys, ["intrinsics", "--images", str(tmp_path / "views")], tmp_path / "r.json"
    )
    assert "no ChArUco board" in err and "3 images" in err


def test_wrong_dictionary_names_the_right_one(
    image_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    args = ["intrinsics", "--images", str(image_folder), "--dictionary", "DICT_6X6_250"]
    err = one_line_error(capsys, args, tmp_path / "r.json")
    assert "no DICT_6X6_250 markers" in err and "--dictionary DICT_4X4_50" in err


def test_unknown_dictionary_name(
    image_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    args = ["intrinsics", "--images", str(image_folder), "--dictionary", "DICT_5X5_1000000"]
    assert "not an OpenCV ArUco dictionary" in one_line_error(capsys, args, tmp_path / "r.json")


def test_episode_without_tracker_poses(
    tmp_path: Path, capsys: pytest.CaptureFixture, robot_file: Path
) -> None:
    path = tmp_path / "no_trackers.mcap"
    sim_episode(path, SimEpisodeConfig(viewpoints=2, trackers=False, lost_viewpoint=None))
    lens = FisheyeIntrinsics.default()
    intr = tmp_path / "intrinsics.json"
    intr.write_text(
        json.dumps({"K": lens.K.tolist(), "D": lens.D.tolist(), "image_size": [640, 480]})
    )
    args = [
        "extrinsics",
        "--episode",
        str(path),
        "--robot-camera-to-ee",
        str(robot_file),
        "--intrinsics",
        str(intr),
    ]
    err = one_line_error(capsys, args, tmp_path / "r.json")
    assert "no reference tracker poses (/tracker/reference/pose)" in err


def test_extrinsics_before_intrinsics(
    episode: tuple, robot_file: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    args = ["extrinsics", "--episode", str(episode[0]), "--robot-camera-to-ee", str(robot_file)]
    err = one_line_error(capsys, args, tmp_path / "r.json")
    assert "no camera intrinsics" in err and "uvta-calibrate intrinsics" in err


@pytest.mark.parametrize(
    "content, words", [(None, "no such episode file"), (b"not mcap", "not an MCAP file")]
)
def test_missing_or_broken_episode(
    tmp_path: Path, capsys: pytest.CaptureFixture, content: bytes | None, words: str
) -> None:
    path = tmp_path / "episode.mcap"
    if content is not None:
        path.write_bytes(content)
    assert words in one_line_error(
        capsys, ["intrinsics", "--episode", str(path)], tmp_path / "r.json"
    )


def test_files_that_are_not_images_are_named(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    views = tmp_path / "views"
    views.mkdir()
    (views / "a.png").write_text("version https://git-lfs.github.com/spec/v1\noid sha256:00\n")
    (views / "b.jpg").write_text("not a photo\n")
    err = one_line_error(capsys, ["intrinsics", "--images", str(views)], tmp_path / "r.json")
    assert "no image can be read" in err
    assert "a.png is a Git LFS pointer" in err and "git lfs pull" in err
    assert "b.jpg is text, not an image" in err


def test_chessboard_not_in_view(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rng = np.random.default_rng(1)
    (tmp_path / "views").mkdir()
    for i in range(3):
        img = cv2.GaussianBlur(rng.integers(0, 255, (480, 640), dtype=np.uint8), (0, 0), 3)
        cv2.imwrite(str(tmp_path / "views" / f"wall_{i}.png"), img)
    args = ["intrinsics", "--images", str(tmp_path / "views"), "--pattern", "chessboard"]
    args += ["--squares-x", "9", "--squares-y", "7"]
    err = one_line_error(capsys, args, tmp_path / "r.json")
    assert "no chessboard" in err and "8x6 inner corners" in err and "3 images" in err


def _storage(path: Path, views: list[np.ndarray]) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for i, v in enumerate(views):
        fs.write(f"image_{i}", v.astype(np.float64))
    fs.release()
    return path


def test_points_file_without_image_size(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    pts = _storage(tmp_path / "left.yaml", [np.zeros((24, 2))] * 6)
    err = one_line_error(capsys, ["intrinsics", "--points", str(pts)], tmp_path / "r.json")
    assert "does not give the image size" in err and "--image-size" in err


def test_points_that_do_not_fit_the_board(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    pts = _storage(tmp_path / "left.xml", [np.zeros((30, 2))] * 6)
    args = ["intrinsics", "--points", str(pts), "--image-size", "640x480"]
    err = one_line_error(capsys, args, tmp_path / "r.json")
    assert "image_0 has 30 points" in err and "24 inner corners" in err


def test_points_file_that_is_neither_format(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    pts = tmp_path / "corners.txt"
    pts.write_text("1 2 3\n")
    args = ["intrinsics", "--points", str(pts), "--image-size", "640x480"]
    err = one_line_error(capsys, args, tmp_path / "r.json")
    assert "not an OpenCV FileStorage" in err


def test_existing_out_file_is_kept(
    image_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "mine.json"
    out.write_text("{}")
    args = ["intrinsics", "--images", str(image_folder), "--out", str(out)]
    assert "exists; pass --force" in one_line_error(capsys, args, tmp_path / "r.json")
    assert out.read_text() == "{}"
