"""uvta-calibrate intrinsics on rendered ChArUco views: a folder of files and an episode."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from uvta.calibration.charuco import BoardDetector, BoardSpec
from uvta.calibration.cli import main
from uvta.calibration.intrinsics import IntrinsicsConfig, calibrate, coverage_grid
from uvta.rig_calibration import load_document
from uvta.sim.calibration_episode import SimEpisodeTruth
from uvta.sim.calibration_views import BoardRenderer, SimViews, exact_detections, sample_poses
from uvta.sim.fisheye_render import FisheyeIntrinsics

LENS = FisheyeIntrinsics.default()


def assert_lens(K: np.ndarray) -> None:
    assert abs(K[0, 0] / LENS.K[0, 0] - 1) < 0.005, K
    assert abs(K[1, 1] / LENS.K[1, 1] - 1) < 0.005, K
    assert abs(K[0, 2] - LENS.K[0, 2]) < 1.0 and abs(K[1, 2] - LENS.K[1, 2]) < 1.0, K


@pytest.fixture(scope="module")
def folder_run(image_folder: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    work = tmp_path_factory.mktemp("intrinsics")
    out, rig = work / "intrinsics.json", work / "rig.json"
    rc = main(
        [
            "--rig-calibration",
            str(rig),
            "intrinsics",
            "--images",
            str(image_folder),
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    return {"out": json.loads(out.read_text()), "rig": load_document(rig)}


def test_folder_of_png_and_jpeg_recovers_the_lens(folder_run: dict) -> None:
    doc = folder_run["out"]
    assert_lens(np.array(doc["K"]))
    assert len(doc["D"]) == 4 and doc["image_size"] == [640, 480]
    assert doc["rms_px"] < 0.5
    assert doc["views_used"] == len(doc["per_view"]) >= 15
    assert all(v["rms_px"] < 0.5 and v["corners"] >= 10 for v in doc["per_view"])


def test_blurred_and_partial_views_are_rejected(folder_run: dict, sim_views: SimViews) -> None:
    rejected = {r["view"].rsplit(".", 1)[0]: r["reason"] for r in folder_run["out"]["rejected"]}
    bad = [n for n, k in zip(sim_views.names, sim_views.kind, strict=True) if k != "good"]
    assert set(bad) <= set(rejected)
    blurred = [r for r in rejected.values() if r.startswith("blurred")]
    assert blurred
    for r in blurred:  # the measure, the limit and the flag that changes it
        assert re.fullmatch(
            r"blurred: edges 0\.\d+ of a square wide \(\d+\.\d px of \d+\.\d\), "
            r"(max 0\.\d+ \(--max-edge-width\)|\d\.\d\d x the set's median \d\.\d px, "
            r"max \d\.\d\d x \((the set's spread; )?--max-edge-width-ratio \d(\.\d+)?\))",
            r,
        ), r
    used = {v["view"].rsplit(".", 1)[0] for v in folder_run["out"]["per_view"]}
    assert not used & set(bad)


def test_result_lands_in_the_rig_calibration_file(folder_run: dict) -> None:
    rig = folder_run["rig"]
    section = rig["sections"]["intrinsics"]
    assert section["K"] == folder_run["out"]["K"]
    assert section["date"] and section["tool_version"]
    assert "sha256:" in rig["inputs"]["intrinsics"]


def test_detected_corners_are_within_a_fraction_of_a_pixel(sim_views: SimViews) -> None:
    spec = BoardSpec()
    detector, renderer = BoardDetector(spec), BoardRenderer(spec, LENS)
    errors = []
    for img, pose, kind in zip(
        sim_views.images, sim_views.camera_T_board, sim_views.kind, strict=True
    ):
        if kind != "good":
            continue
        det = detector.detect(img)
        ids, px = renderer.true_corners(pose)
        truth = dict(zip(ids.tolist(), px, strict=True))
        errors += [
            np.linalg.norm(p - truth[i]) for i, p in zip(det.ids, det.image_points, strict=True)
        ]
    assert 0.03 < np.sqrt(np.mean(np.square(errors))) < 0.3


def test_poor_coverage_is_named_by_region(sim_views: SimViews) -> None:
    detector = BoardDetector(BoardSpec())
    dets = [
        detector.detect(img, n) for img, n in zip(sim_views.images, sim_views.names, strict=True)
    ]
    right = [d for d in dets if d.usable and np.median(d.image_points[:, 0]) > 300]
    res = calibrate(right, IntrinsicsConfig(min_views=4))
    assert res.coverage[:, 0].sum() < coverage_grid(right, (640, 480)).sum() * 0.02 + 4
    assert any("left" in w for w in res.warnings), res.warnings


def test_rms_above_the_threshold_is_refused_unless_forced(
    image_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    rig = tmp_path / "rig.json"
    args = [
        "--rig-calibration",
        str(rig),
        "intrinsics",
        "--images",
        str(image_folder),
        "--max-rms",
        "0.01",
    ]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "above --max-rms 0.01" in err[0]
    assert not rig.exists()
    assert main([*args, "--accept-fit"]) == 0
    assert "intrinsics" in load_document(rig)["sections"]


def test_episode_camera_stream_recovers_the_lens(
    episode: tuple[Path, SimEpisodeTruth], tmp_path: Path
) -> None:
    path, _ = episode
    out = tmp_path / "intrinsics.json"
    rc = main(
        [
            "--rig-calibration",
            str(tmp_path / "rig.json"),
            "intrinsics",
            "--episode",
            str(path),
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    doc = json.loads(out.read_text())
    assert_lens(np.array(doc["K"]))
    assert doc["rms_px"] < 0.5
    assert any(r["reason"].startswith("repeat") for r in doc["rejected"])  # still frames


def test_high_resolution_noisy_corners_pass_the_default_rms_limit(tmp_path: Path) -> None:
    # 1920x1208 corners are noisier in pixels: 0.9 px per axis fits ~1.3 px, above 1 px
    lens = FisheyeIntrinsics(1920, 1208, np.diag([696.0, 696.0, 1.0]), LENS.D)
    lens.K[:2, 2] = 960.0, 604.0
    spec = BoardSpec(12, 9, 0.04, 0.03)
    views = exact_detections(sample_poses(spec, lens, 30, 5), lens, spec, 0.9, 5)
    doc = {
        "image_size": [1920, 1208],
        "views": [
            {"name": v.name, "image_points": v.image_points.tolist(),
             "object_points": v.object_points.tolist()}
            for v in views
        ],
    }  # fmt: skip
    points, out = tmp_path / "corners.json", tmp_path / "intrinsics.json"
    points.write_text(json.dumps(doc))
    rig = str(tmp_path / "rig.json")
    args = ["--rig-calibration", rig, "intrinsics", "--points", str(points), "--out", str(out)]
    assert main([*args, "--folds", "0"]) == 0
    res = json.loads(out.read_text())
    assert 1.1 < res["rms_px"] < 1.5 and abs(res["max_rms_px"] - np.hypot(1920, 1208) / 1000) < 1e-9
    assert abs(res["K"][0][0] / 696.0 - 1) < 0.005 and res["held_out"] is None


@pytest.mark.parametrize(
    ("flag", "value", "says"),
    [
        ("--max-edge-width", "2.5", "fraction of the square's size"),  # the old pixels
        ("--max-edge-width", "wide", "not a number"),
        ("--max-edge-width-ratio", "0.9", "at least 1"),
    ],
)
def test_a_blur_limit_out_of_range_is_one_line(
    flag: str, value: str, says: str, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    args = ["--rig-calibration", str(tmp_path / "rig.json"), "intrinsics"]
    with pytest.raises(SystemExit) as stop:
        main([*args, "--images", str(tmp_path), flag, value])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert flag in err and says in err and "Traceback" not in err
    assert not (tmp_path / "rig.json").exists()
