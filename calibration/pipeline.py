"""From inputs to results: the work behind `uvta-calibrate intrinsics` and `extrinsics`.

Each run takes paths and settings and returns a result with the id of its input, so that
the command line only parses, prints and stores.
"""

from __future__ import annotations

import hashlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from uvta.archive.topics import CAMERA_IMAGE, tracker_pose_topic
from uvta.calibration import fisheye
from uvta.calibration.charuco import BoardDetector, Detection
from uvta.calibration.episode_io import Episode
from uvta.calibration.extrinsics import HandEyeConfig, HandEyeResult, HandEyeView, solve_hand_eye
from uvta.calibration.intrinsics import IntrinsicsConfig, IntrinsicsResult, calibrate
from uvta.calibration.pairing import PairingConfig, pair, static_pose
from uvta.calibration.points import load_points
from uvta.calibration.views import (
    Detector,
    check_usable,
    detect_all,
    folder_images,
    judge_set,
    read_episode,
    read_folder,
    unreadable_summary,
)
from uvta.rig_calibration import CalibrationError


def _folder_id(paths: list[Path]) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return f"{paths[0].parent.name}/ ({len(paths)} images) sha256:{h.hexdigest()[:16]}"


def _distinct(views: list[Detection], min_shift_px: float = 8.0) -> list[Detection]:
    """Drop views that repeat the previous kept one (a camera held still at 30 fps)."""
    kept: list[Detection] = []
    for v in views:
        if kept:
            last = kept[-1]
            common, a, b = np.intersect1d(last.ids, v.ids, return_indices=True)
            if len(common) >= len(v.ids) // 2:
                shift = np.median(np.linalg.norm(last.image_points[a] - v.image_points[b], axis=1))
                if shift < min_shift_px:
                    continue
        kept.append(v)
    return kept


def _spread(items: list[Any], n: int) -> list[Any]:
    if len(items) <= n:
        return items
    return [items[int(i)] for i in np.linspace(0, len(items) - 1, n).round()]


@dataclass(frozen=True)
class PointsInput:
    """Correspondences from a file (`--points`), instead of images."""

    path: Path
    object_points: Path | None = None
    image_size: str | None = None  # WIDTHxHEIGHT, when the file does not say


def run_intrinsics(
    detector: Detector,
    images: Path | None = None,
    episode: Path | None = None,
    config: IntrinsicsConfig | None = None,
    max_views: int = 40,
    points: PointsInput | None = None,
) -> tuple[IntrinsicsResult, str]:
    """Fisheye intrinsics from a folder of images, an episode's camera stream or a points file."""
    cfg = config or IntrinsicsConfig()
    if points is not None:
        spec = detector.spec
        detections, _, input_id = load_points(
            points.path,
            points.object_points,
            (spec.squares_x, spec.squares_y),
            spec.square,
            points.image_size,
        )
        usable = [d for d in detections if d.usable]
        if len(usable) < cfg.min_views:
            raise CalibrationError(
                f"--points {points.path}: {len(usable)} usable views of {len(detections)} "
                f"(need {cfg.min_views})"
            )
        return calibrate(detections, cfg), input_id
    if images is not None:
        paths = folder_images(images)
        detections, samples = detect_all(detector, read_folder(paths))
        source, input_id = f"--images {images}", _folder_id(paths)
    elif episode is not None:
        ep = Episode(episode)
        stride = max(1, ep.count(CAMERA_IMAGE) // (4 * max_views))
        frames = ((name, img) for name, _, img in read_episode(ep, stride))
        detections, samples = detect_all(detector, frames)
        source, input_id = f"--episode {episode}", ep.input_id
    else:
        raise CalibrationError("say where the views are: --images DIR or --episode FILE.mcap")
    check_usable(detections, samples, detector, source, cfg.min_views)
    usable = [d for d in detections if d.usable]
    distinct = _distinct(usable)
    chosen = {id(d) for d in _spread(distinct, max_views)}
    distinct_ids = {id(d) for d in distinct}
    for d in usable:
        if id(d) not in distinct_ids:
            d.reason = "repeat: like the view before it"
        elif id(d) not in chosen:
            d.reason = f"thinned: more than --max-views {max_views} views"
    result = calibrate(detections, cfg)
    unreadable = unreadable_summary(detections)
    if unreadable:
        result.warnings.insert(0, unreadable)
    return result, input_id


@dataclass
class ExtrinsicsRun:
    """A hand-eye result and what went into it."""

    result: HandEyeResult
    input_id: str
    frames: int
    rejected: Counter[str] = field(default_factory=Counter)
    reference_spread: tuple[float, float] = (0.0, 0.0)  # mm, deg


def run_extrinsics(
    detector: BoardDetector,
    episode: Path,
    K: np.ndarray,
    D: np.ndarray,
    image_size: tuple[int, int],
    pairing: PairingConfig | None = None,
    config: HandEyeConfig | None = None,
    max_views: int = 80,
    max_pnp_rms_px: float = 2.0,
) -> ExtrinsicsRun:
    """tracker_T_camera and reference_T_board from a calibration episode."""
    ep = Episode(episode)
    ep.require(CAMERA_IMAGE, "camera images", "record with the camera on")
    ep.preload([CAMERA_IMAGE, tracker_pose_topic("reference"), tracker_pose_topic("wrist")])
    reference = ep.poses("reference")
    wrist = ep.poses("wrist")
    if reference.frame_id != wrist.frame_id:
        raise CalibrationError(
            f"--episode {episode.name}: the trackers report in different frames "
            f"({reference.frame_id!r}, {wrist.frame_id!r}); record both from one tracking system"
        )
    lighthouse_T_ref, spread_mm, spread_deg = static_pose(reference)
    if spread_mm > 10.0 or spread_deg > 1.0:
        raise CalibrationError(
            f"--episode {episode.name}: the reference tracker moved during the recording "
            f"({spread_mm:.1f} mm, {spread_deg:.2f} deg); fix it to the table and record again"
        )
    times = np.array([t for t, _ in ep.messages(CAMERA_IMAGE)], np.int64)
    poses, reasons = pair(wrist, times, pairing)
    rejected: Counter[str] = Counter(r.split(":")[0] for r in reasons if r)
    paired = [i for i, r in enumerate(reasons) if not r]
    wanted = set(_spread(paired, max_views))
    seen: list[tuple[int, Detection]] = []
    for i, (_, jpeg) in enumerate(ep.images()):
        if i not in wanted:
            continue
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
        if img is None:
            rejected["unreadable image"] += 1
            continue
        if (img.shape[1], img.shape[0]) != tuple(image_size):
            raise CalibrationError(
                f"--episode {episode.name}: images are {img.shape[1]}x{img.shape[0]} but the "
                f"intrinsics are for {image_size[0]}x{image_size[1]}; calibrate this camera mode"
            )
        seen.append((i, detector.detect(img, f"frame_{i:05d}")))
    judge_set([d for _, d in seen], detector.config)
    found = [(i, d) for i, d in seen if d.usable]
    rejected.update(d.reason.split(":")[0] for _, d in seen if not d.usable)
    rvecs, tvecs, rms = fisheye.solve_pnp(
        [d.object_points for _, d in found], [d.image_points for _, d in found], K, D
    )
    views: list[HandEyeView] = []
    ref_T_lighthouse = np.linalg.inv(lighthouse_T_ref)
    for (i, det), r, t, e in zip(found, rvecs, tvecs, rms, strict=True):
        if e > max_pnp_rms_px:
            rejected["board pose misfit"] += 1
            continue
        camera_T_board = np.eye(4)
        camera_T_board[:3, :3], camera_T_board[:3, 3] = cv2.Rodrigues(r)[0], t
        views.append(
            HandEyeView(
                det.name,
                ref_T_lighthouse @ poses[i],
                camera_T_board,
                det.object_points,
                det.image_points,
                float(e),
            )
        )
    if not views and len(times):
        raise CalibrationError(
            f"--episode {episode.name}: none of {len(times)} frames gave a usable view with a "
            f"tracker pose (rejected: {', '.join(f'{k} {v}' for k, v in rejected.most_common())})"
        )
    result = solve_hand_eye(views, K, D, config)
    if spread_mm > 3.0 or spread_deg > 0.5:  # beyond tracking noise
        result.warnings.append(
            f"the reference tracker's pose spread {spread_mm:.1f} mm / {spread_deg:.2f} deg "
            "over the recording: check that it is fixed and well tracked"
        )
    return ExtrinsicsRun(result, ep.input_id, len(times), rejected, (spread_mm, spread_deg))
