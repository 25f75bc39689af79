"""The numpy Kannala-Brandt model against OpenCV's, and the fisheye solve on exact points."""

import cv2
import numpy as np
import pytest

from uvta.calibration import bundle, fisheye
from uvta.calibration.charuco import BoardSpec
from uvta.calibration.intrinsics import IntrinsicsConfig, calibrate
from uvta.sim.calibration_views import exact_detections, sample_poses
from uvta.sim.fisheye_render import FisheyeIntrinsics

LENS = FisheyeIntrinsics.default()


def test_projection_matches_opencv_in_front_of_the_lens() -> None:
    rng = np.random.default_rng(1)
    theta = rng.uniform(0.0, np.deg2rad(85.0), 500)
    phi = rng.uniform(0, 2 * np.pi, 500)
    dist = rng.uniform(0.05, 2.0, 500)
    pts = dist[:, None] * np.stack(
        [np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=1
    )
    ours = fisheye.project(pts, LENS.K, LENS.D)
    theirs, _ = cv2.fisheye.projectPoints(
        pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), LENS.K, LENS.D
    )
    assert np.abs(ours - theirs.reshape(-1, 2)).max() < 1e-9


def test_solver_derivatives_match_opencvs_jacobian() -> None:
    # cv2.fisheye.projectPoints returns d pixel / d (f, c, k, rvec, tvec, alpha)
    rng = np.random.default_rng(2)
    obj = np.c_[rng.uniform(-0.1, 0.1, (60, 2)), np.zeros(60)]
    rvec, tvec = np.array([0.3, -0.2, 0.1]), np.array([0.02, -0.01, 0.15])
    px, jac = cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, LENS.K, LENS.D)
    jac = jac.reshape(-1, 2, 15)
    cam = obj @ cv2.Rodrigues(rvec)[0].T + tvec
    intr = np.r_[LENS.K[0, 0], LENS.K[1, 1], LENS.K[0, 2], LENS.K[1, 2], LENS.D]
    ours, d_cam, d_intr = bundle.project_with_jacobians(cam, intr)
    assert np.abs(ours - px.reshape(-1, 2)).max() < 1e-9
    assert np.abs(d_intr - jac[:, :, :8]).max() < 1e-9 * np.abs(jac[:, :, :8]).max()
    assert np.abs(d_cam - jac[:, :, 11:14]).max() < 1e-9 * np.abs(d_cam).max()  # d/d tvec


def test_rays_invert_the_projection_beyond_90_degrees() -> None:
    # The lens sees ~95 degrees off the axis at the top and bottom of the image: rays there
    # point backwards (z < 0), which OpenCV's x/z undistortion cannot express.
    theta = np.deg2rad(np.array([0.0, 30.0, 60.0, 89.0, 93.0, 95.0]))
    dirs = np.stack([np.sin(theta) * 0.6, np.sin(theta) * 0.8, np.cos(theta)], axis=1)
    px = fisheye.project(dirs, LENS.K, LENS.D)
    back = fisheye.rays(px, LENS.K, LENS.D)
    assert np.abs(back - dirs).max() < 1e-9
    assert back[-1, 2] < 0


@pytest.mark.parametrize("seed", [0, 1])
def test_recovers_the_lens_from_points_with_0_3_px_noise(seed: int) -> None:
    spec = BoardSpec()
    views = exact_detections(sample_poses(spec, LENS, 36, seed), LENS, spec, 0.3, seed)
    res = calibrate(views, IntrinsicsConfig())
    K = LENS.K
    assert abs(res.K[0, 0] / K[0, 0] - 1) < 0.005
    assert abs(res.K[1, 1] / K[1, 1] - 1) < 0.005
    assert abs(res.K[0, 2] - K[0, 2]) < 1.0 and abs(res.K[1, 2] - K[1, 2]) < 1.0
    # 0.3 px per axis is 0.42 px per corner; the fit leaves a little less
    assert 0.3 < res.rms_px < 0.5
    assert res.views_used == len(views) >= 30
    # the record says truly what OpenCV did from the same start
    f = res.opencv["focal_guess_px"]
    guess = np.array([[f, 0, 320], [0, f, 240], [0, 0, 1.0]])
    flags = cv2.fisheye.CALIB_USE_INTRINSIC_GUESS | cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC
    flags |= cv2.fisheye.CALIB_FIX_SKEW
    try:
        cv2.fisheye.calibrate(
            [v.object_points.reshape(-1, 1, 3) for v in views],
            [v.image_points.reshape(-1, 1, 2) for v in views],
            (640, 480), guess, np.zeros((4, 1)), flags=flags, criteria=(3, 20, 1e-6),
        )  # fmt: skip
        assert "failed" not in res.solver and "gave fx" in res.solver
    except cv2.error:
        assert "cv2.fisheye.calibrate from a focal guess" in res.solver and "failed" in res.solver
    assert "diverged" not in res.solver
