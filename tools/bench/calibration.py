"""Calibration benchmark: speed against OpenCV on real data, then accuracy on simulated data.

    python tools/bench/calibration.py [--seeds 10] [--noise 0.3] [--repeats 3]

First, on the shared real data where present (next to the repository, shared/data/
calibration): OpenCV's 34-view fisheye test corners and the 24 real chessboard photos
(corners detected once, the same corners for both solvers), and 60 simulated views of a
1920x1208 fisheye (no real set of that size is available): the median time of
`calibrate()` (with and without the k-fold held-out error) and of `cv2.fisheye.calibrate`
(OpenCV's own test flags), measured alternately in this run, and their ratio.

Then per seed: (1) fisheye intrinsics from the exact corner pixels of 36 views with `--noise` px
Gaussian noise per axis (the solver alone); (2) the same from 22 rendered ChArUco images
(detector and solver: blur, sensor noise, blurred and partial views to reject); (3) hand-eye from a
simulated calibration episode (trackers at 100 Hz with 0.5 mm / 0.1 deg noise per sample),
using the intrinsics of (2). Prints the errors, the solve times and the done-when bounds:
fx/fy within 0.5 %, cx/cy within 1 px, rms < 0.5 px; hand-eye within 0.1 deg and 1 mm.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from uvta.calibration.charuco import BoardDetector, BoardSpec, Detection, DetectionConfig
from uvta.calibration.chessboard import ChessboardDetector, ChessboardSpec
from uvta.calibration.extrinsics import difference
from uvta.calibration.intrinsics import IntrinsicsConfig, IntrinsicsResult, calibrate
from uvta.calibration.pipeline import run_extrinsics
from uvta.calibration.points import load_points
from uvta.calibration.sharpness import SharpnessLimits
from uvta.sim.calibration_episode import SimEpisodeConfig, sim_episode
from uvta.sim.calibration_views import SimConfig, exact_detections, sample_poses, simulate_views
from uvta.sim.fisheye_render import FisheyeIntrinsics

LENS = FisheyeIntrinsics.default()
SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "calibration"
OPENCV_TEST_FLAGS = (
    cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC
    | cv2.fisheye.CALIB_CHECK_COND
    | cv2.fisheye.CALIB_FIX_SKEW
)


def opencv_calibrate(views: list[Detection]) -> float:
    """`cv2.fisheye.calibrate` as OpenCV's own test calls it (without the condition check
    when that rejects a view); returns its focal length fx."""
    obj = [v.object_points.reshape(-1, 1, 3) for v in views]
    img = [v.image_points.reshape(-1, 1, 2) for v in views]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 20, 1e-6)
    size = views[0].image_size
    try:
        _, K, *_ = cv2.fisheye.calibrate(
            obj, img, size, None, None, flags=OPENCV_TEST_FLAGS, criteria=crit
        )
    except cv2.error:
        flags = OPENCV_TEST_FLAGS & ~cv2.fisheye.CALIB_CHECK_COND
        _, K, *_ = cv2.fisheye.calibrate(obj, img, size, None, None, flags=flags, criteria=crit)
    return float(K[0, 0])


def timed(fn: Callable[[], object]) -> tuple[float, object]:
    """(wall seconds, result) of one call."""
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def speed_sets() -> list[tuple[str, list[Detection]]]:
    """The data sets of the speed comparison: real where present, and a simulated large one."""
    sets = []
    cv_set = SHARED / "opencv_fisheye_1280x800"
    if cv_set.is_dir():
        views, _, _ = load_points(
            cv_set / "left.xml", cv_set / "object.xml", (9, 7), 0.0244, "1280x800"
        )
        sets.append(("OpenCV test corners, 34 views 1280x800", views))
    photos = SHARED / "fisheye_chessboard_800x503"
    if photos.is_dir():
        # every detected board, soft ones too: both solvers get the same corners
        det = ChessboardDetector(
            ChessboardSpec(9, 7, 0.025), DetectionConfig(sharpness=SharpnessLimits(np.inf))
        )
        views = [det.detect(cv2.imread(str(p), 0), p.name) for p in sorted(photos.glob("*.png"))]
        sets.append(("real chessboard photos, 800x503", [v for v in views if len(v.ids)]))
    big = FisheyeIntrinsics(1920, 1208, FisheyeIntrinsics.default(1920, 1208).K, LENS.D)
    big.K[0, 0] = big.K[1, 1] = 696.0
    spec = BoardSpec(12, 9, 0.04, 0.03)
    views = exact_detections(sample_poses(spec, big, 60, 0), big, spec, 0.9, 0)
    sets.append((f"simulated, {len(views)} views 1920x1208, 0.9 px noise", views))
    return sets


def speed(repeats: int) -> None:
    """Print project / OpenCV time ratios on each speed set."""
    print("speed (median of", repeats, "alternate runs; calibrate() = the whole solve)")
    print(f"  {'set':48s} {'views':>5} {'cv2 s':>6} {'ours s':>6} {'ratio':>5} "
          f"{'+held-out s':>11} {'ratio':>5}  fx ours / cv2")  # fmt: skip
    for name, views in speed_sets():
        t_cv, t_ours, t_full = [], [], []
        fx_cv = fx = float("nan")
        for _ in range(repeats):
            try:
                dt, fx_cv = timed(lambda v=views: opencv_calibrate(v))  # type: ignore[misc]
                t_cv.append(dt)
            except cv2.error as e:
                fx_cv = float("nan")
                t_cv.append(float("nan"))
                why = " ".join(str(getattr(e, "err", e)).split())[:60]
            dt, res = timed(lambda v=views: calibrate(v, IntrinsicsConfig(folds=0)))
            t_ours.append(dt)
            fx = res.K[0, 0]  # type: ignore[attr-defined]
            t_full.append(timed(lambda v=views: calibrate(v, IntrinsicsConfig()))[0])
        c, o, f = (float(np.median(t)) for t in (t_cv, t_ours, t_full))
        note = "" if np.isfinite(c) else f"  (cv2 failed: {why})"
        print(
            f"  {name:48s} {len(views):5d} {c:6.2f} {o:6.2f} {o / c:5.2f} {f:11.2f} "
            f"{f / c:5.2f}  {fx:.2f} / {fx_cv:.2f}{note}",
            flush=True,
        )


def lens_errors(res: IntrinsicsResult) -> tuple[float, float, float, float, float]:
    """(fx %, fy %, cx px, cy px, rms px) of a result against the true lens."""
    K = res.K
    return (
        100 * (K[0, 0] / LENS.K[0, 0] - 1),
        100 * (K[1, 1] / LENS.K[1, 1] - 1),
        K[0, 2] - LENS.K[0, 2],
        K[1, 2] - LENS.K[1, 2],
        res.rms_px,
    )


def run_seed(seed: int, noise: float, work: Path) -> dict[str, float]:
    """All three measurements of one seed."""
    spec = BoardSpec()
    views = simulate_views(SimConfig(seed=seed))
    t = time.perf_counter()
    poses = sample_poses(spec, LENS, 36, seed)
    points = calibrate(exact_detections(poses, LENS, spec, noise, seed), IntrinsicsConfig())
    t_points = time.perf_counter() - t
    detector = BoardDetector(spec)
    t = time.perf_counter()
    dets = [detector.detect(img, n) for img, n in zip(views.images, views.names, strict=True)]
    images = calibrate(dets, IntrinsicsConfig())
    t_images = time.perf_counter() - t
    path = work / f"calibration-{seed}.mcap"
    truth = sim_episode(path, SimEpisodeConfig(seed=seed))
    t = time.perf_counter()
    run = run_extrinsics(detector, path, images.K, images.D, images.image_size)
    t_hand_eye = time.perf_counter() - t
    rot, trans = difference(truth.tracker_T_camera, run.result.tracker_T_camera)
    out = dict(zip(("p_fx", "p_fy", "p_cx", "p_cy", "p_rms"), lens_errors(points), strict=True))
    out.update(zip(("i_fx", "i_fy", "i_cx", "i_cy", "i_rms"), lens_errors(images), strict=True))
    out.update(
        he_deg=rot, he_mm=trans, views=len(run.result.views),
        t_points=t_points, t_images=t_images, t_hand_eye=t_hand_eye,
    )  # fmt: skip
    return out


def main() -> int:
    """Run the benchmark and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--noise", type=float, default=0.3, help="corner noise per axis, px")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per speed set (3)")
    args = ap.parse_args()
    speed(args.repeats)
    if args.seeds <= 0:
        return 0
    rows = []
    print(
        f"{'seed':>4} | points {args.noise} px: {'fx%':>6} {'fy%':>6} {'cx':>5} {'cy':>5} "
        f"{'rms':>5} | images: {'fx%':>6} {'fy%':>6} {'cx':>5} {'cy':>5} {'rms':>5} | "
        f"hand-eye: {'deg':>6} {'mm':>5} {'views':>5} | solve s: pts  img  h-e"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.seeds):
            r = run_seed(seed, args.noise, Path(tmp))
            rows.append(r)
            print(
                f"{seed:4d} | {'':16}{r['p_fx']:6.3f} {r['p_fy']:6.3f} {r['p_cx']:5.2f} "
                f"{r['p_cy']:5.2f} {r['p_rms']:5.3f} |         {r['i_fx']:6.3f} {r['i_fy']:6.3f} "
                f"{r['i_cx']:5.2f} {r['i_cy']:5.2f} {r['i_rms']:5.3f} |           "
                f"{r['he_deg']:6.3f} {r['he_mm']:5.2f} {r['views']:5d} |"
                f"     {r['t_points']:4.2f} {r['t_images']:4.2f} {r['t_hand_eye']:4.2f}",
                flush=True,
            )

    def worst(*keys: str) -> float:
        return max(abs(r[k]) for r in rows for k in keys)

    checks = [
        ("points fx/fy %", worst("p_fx", "p_fy"), 0.5),
        ("points cx/cy px", worst("p_cx", "p_cy"), 1.0),
        ("points rms px", worst("p_rms"), 0.5),
        ("images fx/fy %", worst("i_fx", "i_fy"), 0.5),
        ("images cx/cy px", worst("i_cx", "i_cy"), 1.0),
        ("images rms px", worst("i_rms"), 0.5),
        ("hand-eye deg", worst("he_deg"), 0.1),
        ("hand-eye mm", worst("he_mm"), 1.0),
    ]
    print("\nworst over seeds (bound):")
    for name, value, bound in checks:
        print(f"  {name:16s} {value:7.3f}  ({bound})  {'ok' if value < bound else 'OVER'}")
    times = {k: np.median([r[k] for r in rows]) for k in ("t_points", "t_images", "t_hand_eye")}
    print(
        f"median solve time: points {times['t_points']:.2f} s, images (detect + solve) "
        f"{times['t_images']:.2f} s, hand-eye (read, detect, PnP, solve) "
        f"{times['t_hand_eye']:.2f} s"
    )
    return 0 if all(v < b for _, v, b in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
