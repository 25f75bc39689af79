"""Calibration views: images from a folder or an episode, detected and judged one by one.

When nothing usable is found, `check_usable` says why in one line: no images, no board,
markers of another dictionary than the one named, only blurred or partial views.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Iterator
from pathlib import Path

import cv2
import numpy as np
from uvta.calibration.charuco import BoardDetector, Detection, guess_dictionary
from uvta.calibration.episode_io import Episode

from uvta.rig_calibration import CalibrationError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def folder_images(folder: Path) -> list[Path]:
    """The image files of a folder, sorted by name; one-line error when there are none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"--images {folder}: no such folder")
    paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise CalibrationError(
            f"--images {folder}: the folder has no images ({', '.join(IMAGE_SUFFIXES)})"
        )
    return paths


def read_folder(paths: Iterable[Path]) -> Iterator[tuple[str, np.ndarray | None]]:
    """(file name, grey image or None when unreadable) of each path."""
    for p in paths:
        yield p.name, cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)


def read_episode(episode: Episode, stride: int = 1) -> Iterator[tuple[str, int, np.ndarray | None]]:
    """(frame name, capture time ns, grey image) of every `stride`-th wrist camera frame."""
    for i, (t, jpeg) in enumerate(episode.images()):
        if i % stride == 0:
            img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
            yield f"frame_{i:05d}", t, img


def detect_all(
    detector: BoardDetector, images: Iterable[tuple[str, np.ndarray | None]]
) -> tuple[list[Detection], dict[str, np.ndarray]]:
    """Detections of every image, and a few of the images kept for diagnosing failures."""
    out: list[Detection] = []
    samples: dict[str, np.ndarray] = {}
    size: tuple[int, int] | None = None
    for name, img in images:
        if img is None:
            bad = Detection(name, (0, 0), np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 3)), 0)
            bad.reason = "unreadable image"
            out.append(bad)
            continue
        here = (img.shape[1], img.shape[0])
        if size is None:
            size = here
        elif here != size:
            raise CalibrationError(
                f"{name}: image size {here[0]}x{here[1]} differs from {size[0]}x{size[1]} "
                "of the first image; calibrate one camera mode at a time"
            )
        if len(samples) < 3:
            samples[name] = img
        out.append(detector.detect(img, name))
    return out, samples


def check_usable(
    detections: list[Detection],
    samples: dict[str, np.ndarray],
    detector: BoardDetector,
    source: str,
    min_views: int,
) -> list[Detection]:
    """The usable views, or a one-line CalibrationError naming what went wrong."""
    good = [d for d in detections if d.usable]
    if len(good) >= min_views:
        return good
    n = len(detections)
    spec = detector.spec
    if not any(d.markers for d in detections):
        for img in samples.values():
            other = guess_dictionary(img, spec.dictionary)
            if other:
                raise CalibrationError(
                    f"{source}: no {spec.dictionary} markers in {n} images, but {other} "
                    f"markers are there: pass --dictionary {other}"
                )
        raise CalibrationError(
            f"{source}: no ChArUco board ({spec.describe()}) in any of {n} images; "
            "check that the board is in view and the board flags match it"
        )
    if not any(len(d.ids) for d in detections):
        raise CalibrationError(
            f"{source}: markers found but no board corners in {n} images; check --squares-x, "
            "--squares-y, --square and --marker against the printed board"
        )
    why = Counter(d.reason.split(":")[0] for d in detections if not d.usable)
    listed = ", ".join(f"{k} {v}" for k, v in why.most_common())
    raise CalibrationError(
        f"{source}: only {len(good)} usable views of {n} (need {min_views}; rejected: "
        f"{listed}); take more sharp views with most of the board in the image"
    )
