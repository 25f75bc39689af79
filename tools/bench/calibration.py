"""Calibration benchmark: recovered intrinsics and hand-eye against ground truth, per seed.

    python tools/bench/calibration.py [--seeds 10] [--noise 0.3]

Per seed: (1) fisheye intrinsics from the exact corner pixels of 36 views with `--noise` px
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
from pathlib import Path

import numpy as np
from uvta.calibration.charuco import BoardDetector, BoardSpec
from uvta.calibration.extrinsics import difference
from uvta.calibration.intrinsics import IntrinsicsConfig, IntrinsicsResult, calibrate
from uvta.calibration.pipeline import run_extrinsics
from uvta.sim.calibration_episode import SimEpisodeConfig, sim_episode
from uvta.sim.calibration_views import SimConfig, exact_detections, sample_poses, simulate_views
from uvta.sim.fisheye_render import FisheyeIntrinsics

LENS = FisheyeIntrinsics.default()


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
    args = ap.parse_args()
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
