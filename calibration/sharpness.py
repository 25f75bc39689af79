"""How sharp a view of a board is, judged against the board's size in the image and the set.

A pixel limit on edge width does not hold across cameras: the same lens at 2.4 times the
resolution draws every edge 2.4 times as many pixels wide. So a view is blurred when its
edges are wide for its squares as imaged (a fraction of a square: the same photos at any
size read the same), or wide for its set: more than a ratio times the set's median width,
or beyond the set's own spread if that is wider (a soft lens's views range 1.2-3.9 px
with none spoiled; a sharp set's 1.7-2.1 px, where one of 3.5 px moved).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import cv2
import numpy as np

#: the flags that change each limit, named in every rejection
FRACTION_FLAG = "--max-edge-width"
RATIO_FLAG = "--max-edge-width-ratio"
#: fewer measured views than this and the set's median says too little to judge by
MIN_VIEWS_FOR_MEDIAN = 5
#: robust sigmas of the set's log widths that a view may lie above its median
SPREAD_SIGMAS = 4.0


@dataclass(frozen=True)
class Sharpness:
    """The blur measure of one view: edge rise width against the square size, worse axis."""

    fraction: float  # median edge width / corner spacing (nan when not measurable)
    width_px: float  # median edge width on that axis
    square_px: float  # median corner spacing on that axis

    @classmethod
    def unmeasured(cls) -> Sharpness:
        """No edge could be measured (too few corners or too little contrast)."""
        nan = float("nan")
        return cls(nan, nan, nan)


@dataclass(frozen=True)
class SharpnessLimits:
    """When a view counts as blurred."""

    max_fraction: float = 0.3  # edge width over this share of a square: blurred
    max_ratio: float = 1.5  # edge width over this many times the set's median: blurred

    def __post_init__(self) -> None:
        if not self.max_fraction > 0.0:
            raise ValueError(f"max_fraction must be positive, got {self.max_fraction}")
        if not self.max_ratio >= 1.0:
            raise ValueError(f"max_ratio must be at least 1, got {self.max_ratio}")


@dataclass(frozen=True)
class SetSharpness:
    """What a set's views say about its own sharpness."""

    median_px: float  # median edge width of the views
    spread: float  # robust sigma (1.4826 MAD) of the views' log edge widths

    def max_ratio(self, limits: SharpnessLimits) -> float:
        """Times the median a view may reach: the limit's, or the set's spread if wider."""
        return max(limits.max_ratio, float(np.exp(SPREAD_SIGMAS * self.spread)))


def measure(grey: np.ndarray, ids: np.ndarray, points: np.ndarray, row_len: int) -> Sharpness:
    """Blur measure of a view: per axis (along rows, along columns) the median of each edge's
    rise width over its corner spacing; the worse axis counts.

    Each chessboard edge between two neighbouring corners separates a black square from a
    white one; the intensity profile across its middle rises over about 2 px when sharp.
    Rows and columns are measured apart, so a motion blur in any direction shows in one.
    `row_len` is the number of inner corners a row, so corner i + row_len is below corner i.
    """
    grey = grey.astype(np.float32)  # once: remap of float samples keeps sub-level slopes
    where = {int(i): k for k, i in enumerate(ids)}
    widths: list[list[float]] = [[], []]
    lengths: list[list[float]] = [[], []]
    for i, k in where.items():
        for axis, j in ((0, i + 1), (1, i + row_len)):
            if axis == 0 and (i + 1) % row_len == 0:
                continue  # end of a row
            if j not in where:
                continue
            a, b = points[k], points[where[j]]
            w = _profile_width(grey, a, b)
            if np.isfinite(w):
                widths[axis].append(w)
                lengths[axis].append(float(np.linalg.norm(b - a)))
    best = Sharpness.unmeasured()
    for w, length in zip(widths, lengths, strict=True):
        if len(w) < 2:
            continue
        w_, n_ = np.asarray(w), np.asarray(length)
        here = Sharpness(float(np.median(w_ / n_)), float(np.median(w_)), float(np.median(n_)))
        if not best.fraction >= here.fraction:  # also replaces nan
            best = here
    return best


def _profile_width(grey: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Rise width (px) of the edge crossing the middle of segment a-b: contrast / slope.

    The profile reaches a fifth of the square on either side, so it scales with the board
    in the image: a wide (blurred) edge of a large board is measured whole.
    """
    length = float(np.linalg.norm(b - a))
    if length < 4.0:
        return float("nan")
    d = (b - a) / length
    n = np.array([-d[1], d[0]])
    half = max(0.2 * length, 1.5)
    s = np.arange(-half, half + 1e-9, 0.25)
    pts = (a + b) / 2 + s[:, None] * n
    prof = cv2.remap(
        grey,
        pts[:, 0].astype(np.float32).reshape(1, -1),
        pts[:, 1].astype(np.float32).reshape(1, -1),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    ).ravel()
    prof = np.convolve(prof.astype(np.float64), np.ones(3) / 3, mode="valid")  # tame noise
    contrast = float(prof.max() - prof.min())
    if contrast < 20:
        return float("nan")  # too little contrast to judge
    return contrast / (float(np.max(np.abs(np.diff(prof)))) / 0.25)


def of_set(measures: list[Sharpness]) -> SetSharpness | None:
    """The median and spread of a set's edge widths, or None when too few were measured."""
    w = np.array([m.width_px for m in measures if np.isfinite(m.width_px)])
    if len(w) < MIN_VIEWS_FOR_MEDIAN:
        return None
    logs = np.log(w)
    mid = float(np.median(logs))
    return SetSharpness(float(np.exp(mid)), 1.4826 * float(np.median(np.abs(logs - mid))))


def why_blurred(m: Sharpness, views: SetSharpness | None, limits: SharpnessLimits) -> str:
    """The rejection reason of a view ("blurred: ...", with its measure, the limit and the
    flag that changes it), or "" when it is sharp enough. `views`: the set it belongs to."""
    if not np.isfinite(m.fraction):
        return ""  # nothing to judge by: the corner fit decides
    measured = f"edges {m.fraction:.3f} of a square wide ({m.width_px:.1f} px of {m.square_px:.1f})"
    if m.fraction > limits.max_fraction:
        return f"blurred: {measured}, max {limits.max_fraction:g} ({FRACTION_FLAG})"
    if views is None:
        return ""
    ratio, most = m.width_px / views.median_px, views.max_ratio(limits)
    if ratio <= most:
        return ""
    why = RATIO_FLAG if most == limits.max_ratio else f"the set's spread; {RATIO_FLAG}"
    return (
        f"blurred: {measured}, {ratio:.2f} x the set's median {views.median_px:.1f} px, "
        f"max {most:.2f} x ({why} {limits.max_ratio:g})"
    )


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def fraction_arg(text: str) -> float:
    """argparse type of --max-edge-width: a fraction of a square, in (0, 1]."""
    v = _number(text)
    if not 0.0 < v <= 1.0:  # also refuses nan
        raise argparse.ArgumentTypeError(
            f"{text}: a fraction of the square's size in the image, above 0 and at most 1 "
            "(no longer pixels: 0.25 is an edge a quarter of a square wide)"
        )
    return v


def ratio_arg(text: str) -> float:
    """argparse type of --max-edge-width-ratio: at least 1."""
    v = _number(text)
    if not v >= 1.0:  # also refuses nan
        raise argparse.ArgumentTypeError(f"{text}: times the set's median, at least 1")
    return v
