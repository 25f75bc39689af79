"""uvta-calibrate ... --report FILE.html: the real fisheye photos' report shows their coverage
gap, per-view errors, held-out error and residuals; the hand-eye report of a simulated episode;
an existing report is kept without --force."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from uvta.calibration.cli import main
from uvta.calibration.intrinsics import CELL_NAMES
from uvta.sim.calibration_episode import SimEpisodeTruth

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "calibration"
PHOTOS = SHARED / "fisheye_chessboard_800x503"
_IMG = re.compile(r'<img class="plot" src="data:image/png;base64,([^"]+)"')


def _plots(page: str) -> list[np.ndarray]:
    out = []
    for data in _IMG.findall(page):
        img = cv2.imdecode(np.frombuffer(base64.b64decode(data), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[1] >= 500 and img.std() > 10
        out.append(img)
    return out


def _sections(page: str) -> list[str]:
    return re.findall(r"<h2>([^<]+)</h2>", page)


@pytest.fixture(scope="module")
def photos_report(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, dict]:
    if not PHOTOS.is_dir():
        pytest.skip(f"the shared calibration data ({SHARED}) is not next to the repository")
    work = tmp_path_factory.mktemp("photos")
    args = ["--rig-calibration", str(work / "rig.json"), "intrinsics", "--images", str(PHOTOS)]
    args += ["--pattern", "chessboard", "--squares-x", "9", "--squares-y", "7"]
    args += ["--out", str(work / "i.json")]
    args += ["--report", str(work / "report.html")]
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        assert main(args) == 0
    return (work / "report.html").read_text(), json.loads((work / "i.json").read_text())


def test_real_photos_report_shows_their_coverage_gap(photos_report: tuple[str, dict]) -> None:
    page, doc = photos_report
    grid = np.array(doc["coverage_corners_3x3"])
    # The photos leave the image corners nearly empty (the calibration's own warning says so)
    poor = [CELL_NAMES[r][c] for r in range(3) for c in range(3) if grid[r, c] < 0.02 * grid.sum()]
    assert {"top-left", "top-right"} <= set(poor)
    warning = re.search(r'<p class="warning"><b>WARNING</b>: ([^<]+)</p>', page)
    assert warning and "poor coverage" in warning.group(1)
    for cell in poor:
        assert cell in warning.group(1)
    assert _sections(page) == [
        "Lens model and fit",
        "Corner coverage",
        "Reprojection error per view",
        "Residual vectors",
        "Rejected views",
    ]
    assert len(_plots(page)) == 3
    assert f"{doc['held_out']['rms_px']:.3f} px" in page
    assert f"{doc['K'][0][0]:.2f}" in page and "Kannala-Brandt" in page
    assert f"over {1152 - doc['corners_dropped']} of 1152 corners" in page


def test_an_existing_report_is_kept_without_force(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    report = tmp_path / "r.html"
    report.write_text("mine")
    args = [
        "--rig-calibration",
        str(tmp_path / "rig.json"),
        "intrinsics",
        "--points",
        str(tmp_path / "none.json"),
        "--report",
        str(report),
    ]
    (tmp_path / "none.json").write_text(json.dumps({"image_size": [640, 480], "views": []}))
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("uvta-calibrate intrinsics: error:"), err
    assert report.read_text() == "mine"


def test_hand_eye_report_of_a_simulated_episode(
    episode: tuple[Path, SimEpisodeTruth], robot_file: Path, tmp_path: Path
) -> None:
    path, _ = episode
    rig = tmp_path / "rig.json"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["--rig-calibration", str(rig), "intrinsics", "--episode", str(path)]) == 0
        args = [
            "--rig-calibration",
            str(rig),
            "extrinsics",
            "--episode",
            str(path),
            "--robot-camera-to-ee",
            str(robot_file),
            "--out",
            str(tmp_path / "x.json"),
            "--report",
            str(tmp_path / "x.html"),
        ]
        assert main(args) == 0
    page = (tmp_path / "x.html").read_text()
    doc = json.loads((tmp_path / "x.json").read_text())
    assert _sections(page) == [
        "Solution",
        "Corner coverage",
        "Pose residual per view",
        "Reprojection error per view",
        "Residual vectors",
        "Rejected",
    ]
    assert len(_plots(page)) == 4
    assert f"rms {doc['residual_mm']['rms']:.2f} mm" in page
    assert f"{doc['views_used']} of" in page
