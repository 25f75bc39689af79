"""Corner correspondences from a file, so that corners from any detector can be calibrated.

Two formats. JSON (`.json` with a "views" list)::

    {"image_size": [1280, 800],
     "views": [{"name": "view_0", "image_points": [[u, v], ...],
                "object_points": [[x, y, z], ...]}, ...]}

and OpenCV FileStorage (XML or YAML, as `cv::FileStorage` writes it): one top-level node
per view holding its pixels, as a flat list (u0 v0 u1 v1 ...), a list of pairs or a
matrix; `image_width` / `image_height` nodes give the image size when present. Board
points come from each view's "object_points", from a second file of the same layout
(`--object-points`: one node per view, or a single node for all), or, when neither is
given, from the board flags: the inner-corner grid row by row, x fastest.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np

from uvta.calibration.charuco import Detection
from uvta.rig_calibration import CalibrationError

SIZE_KEYS = ("image_width", "image_height")


def _node_values(node: cv2.FileNode) -> np.ndarray:
    """All numbers of a FileStorage node, flattened (a matrix, a list, nested lists)."""
    if node.isMap():
        mat = node.mat()
        return np.zeros(0) if mat is None else np.asarray(mat, float).ravel()
    if node.isSeq():
        parts = [_node_values(node.at(i)) for i in range(node.size())]
        return np.concatenate(parts) if parts else np.zeros(0)
    if node.isReal() or node.isInt():
        return np.array([node.real()])
    return np.zeros(0)


def _read_storage(path: Path, what: str) -> tuple[list[str], list[np.ndarray], dict[str, int]]:
    """(node names, flat numbers of each, image size entries) of a FileStorage file."""
    head = path.read_bytes()[:64].lstrip()
    fs = None
    if head.startswith((b"<?xml", b"<opencv_storage", b"%YAML")):  # else OpenCV logs noise
        try:
            fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError):  # a damaged file raises either
            fs = None
    if fs is None or not fs.isOpened():
        raise CalibrationError(
            f"{what} {path}: not an OpenCV FileStorage (XML/YAML) or points JSON file"
        )
    root = fs.root()
    names, values, size = [], [], {}
    for key in root.keys():  # noqa: SIM118 (a cv2.FileNode, not a dict)
        node = root.getNode(key)
        if key in SIZE_KEYS:
            size[key] = int(node.real())
            continue
        names.append(key)
        values.append(_node_values(node))
    fs.release()
    if not names:
        raise CalibrationError(f"{what} {path}: no point lists in it")
    return names, values, size


def _shaped(values: np.ndarray, dims: int, what: str, name: str) -> np.ndarray:
    if values.size == 0 or values.size % dims:
        raise CalibrationError(
            f"{what}: {name} has {values.size} numbers, not a list of {dims}-D points"
        )
    return values.reshape(-1, dims)


def _grid_for(n: int, squares: tuple[int, int], square: float) -> np.ndarray | None:
    """The board flags' inner-corner grid with n corners (either orientation), or None."""
    a, b = squares[0] - 1, squares[1] - 1
    if a * b != n:
        return None
    grid = np.mgrid[0:b, 0:a].reshape(2, -1).T[:, ::-1].astype(float) * square
    return np.c_[grid, np.zeros(n)]


def _check_file(path: Path, what: str) -> None:
    if not path.is_file():
        raise CalibrationError(f"{what} {path}: no such file")


def _parse_size(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise CalibrationError(
            f"--image-size {text!r}: give it as WIDTHxHEIGHT, e.g. 1280x800"
        ) from None
    if w <= 0 or h <= 0:
        raise CalibrationError(f"--image-size {text!r}: width and height must be positive")
    return w, h


def _json_views(path: Path, doc: object) -> tuple[list[dict], tuple[int, int] | None]:
    if not isinstance(doc, dict) or not isinstance(doc.get("views"), list):
        raise CalibrationError(
            f'--points {path}: a JSON points file needs a "views" list (see --help)'
        )
    size = doc.get("image_size")
    try:
        size_t = None if size is None else (int(size[0]), int(size[1]))
    except (TypeError, ValueError, IndexError):
        raise CalibrationError(f"--points {path}: image_size must be [width, height]") from None
    return doc["views"], size_t


def load_points(
    path: Path,
    object_path: Path | None,
    squares: tuple[int, int],
    square: float,
    image_size: str | None = None,
    min_corners: int = 8,
) -> tuple[list[Detection], tuple[int, int], str]:
    """Views (as detections) of a points file, the image size, and the input's id."""
    path = Path(path)
    _check_file(path, "--points")
    h = hashlib.sha256(path.read_bytes())
    views: list[tuple[str, np.ndarray, np.ndarray | None]] = []
    size = _parse_size(image_size)
    if path.suffix.lower() == ".json":
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, ValueError) as e:
            raise CalibrationError(f"--points {path}: not valid JSON ({e})") from None
        items, file_size = _json_views(path, doc)
        size = size or file_size
        for i, v in enumerate(items):
            if not isinstance(v, dict) or "image_points" not in v:
                raise CalibrationError(f'--points {path}: view {i} has no "image_points"')
            name = str(v.get("name", f"view_{i}"))
            try:
                img = np.asarray(v["image_points"], float)
                obj = None if "object_points" not in v else np.asarray(v["object_points"], float)
            except (TypeError, ValueError):
                raise CalibrationError(
                    f"--points {path}: view {name} has non-numeric points"
                ) from None
            views.append((name, _shaped(img.ravel(), 2, f"--points {path}", name), obj))
    else:
        names, values, file_size = _read_storage(path, "--points")
        if size is None and all(k in file_size for k in SIZE_KEYS):
            size = (file_size["image_width"], file_size["image_height"])
        views = [
            (n, _shaped(v, 2, f"--points {path}", n), None)
            for n, v in zip(names, values, strict=True)
        ]
    if size is None:
        raise CalibrationError(
            f"--points {path}: the file does not give the image size; pass --image-size WxH"
        )
    shared: list[np.ndarray] | None = None
    if object_path is not None:
        _check_file(Path(object_path), "--object-points")
        h.update(Path(object_path).read_bytes())
        onames, ovalues, _ = _read_storage(Path(object_path), "--object-points")
        what = f"--object-points {object_path}"
        shared = [_shaped(v, 3, what, n) for n, v in zip(onames, ovalues, strict=True)]
        if len(shared) not in (1, len(views)):
            raise CalibrationError(
                f"--object-points {object_path}: {len(shared)} point lists for {len(views)} "
                "views; give one per view or one for all"
            )
    out = []
    for i, (name, img, obj) in enumerate(views):
        if obj is None and shared is not None:
            obj = shared[0] if len(shared) == 1 else shared[i]
        if obj is None:
            obj = _grid_for(len(img), squares, square)
            if obj is None:
                inner = (squares[0] - 1) * (squares[1] - 1)
                raise CalibrationError(
                    f"--points {path}: {name} has {len(img)} points but a board of "
                    f"{squares[0]}x{squares[1]} squares has {inner} inner corners; pass "
                    "--object-points FILE or the right --squares-x/--squares-y"
                )
        obj = _shaped(np.asarray(obj, float).ravel(), 3, f"--points {path}", name)
        if len(obj) != len(img):
            raise CalibrationError(
                f"--points {path}: {name} has {len(img)} image points but {len(obj)} board points"
            )
        det = Detection(name, size, np.arange(len(img)), img, obj, 0)
        if len(img) < min_corners:
            det.reason = f"partial: {len(img)} points (need {min_corners})"
        out.append(det)
    input_id = f"{path.name} ({len(out)} views) sha256:{h.hexdigest()[:16]}"
    return out, size, input_id
