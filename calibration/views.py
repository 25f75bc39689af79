"""Calibration views: images from a folder or an episode, detected and judged one by one.

When nothing usable is found, `check_usable` says why in one line: no images, unreadable
files (a Git LFS pointer, text saved under an image name), no board, markers of another
dictionary than the one named, only blurred or partial views.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from uvta.calibration.charuco import BoardDetector, Detection, DetectionConfig, guess_dictionary
from uvta.calibration.episode_io import Episode
from uvta.calibration.sharpness import of_set, why_blurred
from uvta.rig_calibration import CalibrationError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
UNREADABLE = "unreadable"  # the reason's first word for files that are not images


class Detector(Protocol):
    """A board detector: ChArUco (`charuco.BoardDetector`) or chessboard."""

    kind: str
    spec: Any  # has describe() and to_dict()
    config: DetectionConfig

    def detect(self, image: np.ndarray, name: str = "") -> Detection: ...


def why_unreadable(path: Path) -> str:
    """What a file that OpenCV cannot decode is instead, in a few words."""
    try:
        head = path.read_bytes()[:512]
    except OSError as e:
        return f"cannot be read ({e.strerror or e})"
    if not head:
        return "an empty file"
    if head.startswith(b"version https://git-lfs"):
        return "a Git LFS pointer, not the image: run git lfs pull"
    try:
        head.decode("utf-8")
    except UnicodeDecodeError:
        return "not an image OpenCV can decode"
    return "text, not an image"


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


def read_folder(paths: Iterable[Path]) -> Iterator[tuple[str, np.ndarray | str]]:
    """(file name, grey image, or why it is not one) of each path."""
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        yield p.name, why_unreadable(p) if img is None else img


def read_episode(episode: Episode, stride: int = 1) -> Iterator[tuple[str, int, np.ndarray | None]]:
    """(frame name, capture time ns, grey image) of every `stride`-th wrist camera frame."""
    for i, (t, jpeg) in enumerate(episode.images()):
        if i % stride == 0:
            img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
            yield f"frame_{i:05d}", t, img


def detect_all(
    detector: Detector, images: Iterable[tuple[str, np.ndarray | str | None]]
) -> tuple[list[Detection], dict[str, np.ndarray]]:
    """Detections of every image, and a few of the images kept for diagnosing failures.

    An image given as a string (or None) is a file that could not be decoded: its view is
    rejected as unreadable, with that string as the reason.
    """
    out: list[Detection] = []
    samples: dict[str, np.ndarray] = {}
    size: tuple[int, int] | None = None
    for name, img in images:
        if img is None or isinstance(img, str):
            bad = Detection(name, (0, 0), np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 3)), 0)
            bad.reason = f"{UNREADABLE}: {img or 'not a decodable image'}"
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
    judge_set(out, detector.config)
    return out, samples


def judge_set(detections: list[Detection], config: DetectionConfig) -> None:
    """Reject as blurred the views much softer than the rest of the set (each detection
    already judged itself against the fraction of a square)."""
    views = of_set([d.sharpness for d in detections if len(d.ids)])
    if views is None:
        return
    for d in detections:
        if d.usable:
            d.reason = why_blurred(d.sharpness, views, config.sharpness)


def unreadable_summary(detections: list[Detection]) -> str | None:
    """One line naming each unreadable file once, with what it is, or None."""
    bad = [d for d in detections if d.reason.startswith(UNREADABLE)]
    if not bad:
        return None
    named = "; ".join(f"{d.name} is {d.reason.split(': ', 1)[1]}" for d in bad[:8])
    more = f"; and {len(bad) - 8} more" if len(bad) > 8 else ""
    return f"{len(bad)} unreadable files: {named}{more}"


def check_usable(
    detections: list[Detection],
    samples: dict[str, np.ndarray],
    detector: Detector,
    source: str,
    min_views: int,
) -> list[Detection]:
    """The usable views, or a one-line CalibrationError naming what went wrong."""
    good = [d for d in detections if d.usable]
    if len(good) >= min_views:
        return good
    unreadable = unreadable_summary(detections)
    images = [d for d in detections if not d.reason.startswith(UNREADABLE)]
    n = len(images)
    if not images:
        raise CalibrationError(f"{source}: no image can be read ({unreadable})")
    also = f" ({unreadable})" if unreadable else ""
    spec = detector.spec
    if isinstance(detector, BoardDetector) and not any(d.markers for d in images):
        for img in samples.values():
            other = guess_dictionary(img, detector.spec.dictionary)
            if other:
                raise CalibrationError(
                    f"{source}: no {detector.spec.dictionary} markers in {n} images, but "
                    f"{other} markers are there: pass --dictionary {other}{also}"
                )
    if not any(len(d.ids) for d in images) and not any(d.markers for d in images):
        hint = (
            "check that the whole board is in view and --squares-x/--squares-y count its "
            "squares (not inner corners)"
            if detector.kind == "chessboard"
            else "check that the board is in view and the board flags match it"
        )
        raise CalibrationError(
            f"{source}: no {detector.kind} ({spec.describe()}) in any of {n} images; {hint}{also}"
        )
    if not any(len(d.ids) for d in detections):
        raise CalibrationError(
            f"{source}: markers found but no board corners in {n} images; check --squares-x, "
            "--squares-y, --square and --marker against the printed board"
        )
    why = Counter(d.reason.split(":")[0] for d in images if not d.usable)
    listed = ", ".join(f"{k} {v}" for k, v in why.most_common())
    blurred = [d for d in images if d.reason.startswith("blurred")]
    if blurred:  # the measure, the limit and the flag of one of them
        listed += f"; e.g. {blurred[0].name} {blurred[0].reason}"
    raise CalibrationError(
        f"{source}: only {len(good)} usable views of {n} images (need {min_views}; rejected: "
        f"{listed}); take more sharp views with most of the board in the image{also}"
    )
