"""The plots of an episode's QA page, drawn with matplotlib (Agg, no display) to PNG.

Each function draws one figure from `EpisodeData` into a file and returns its name. Long
series are thinned to a few thousand points: a page plot is ~900 px wide.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, MaxNLocator

from uvta.archive.topics import DIAGNOSTICS
from uvta.capture.report_data import EpisodeData
from uvta.hand import FINGER_JOINTS, FINGERS, JOINT_LOWER, JOINT_NAMES, JOINT_UPPER
from uvta.milestones import MILESTONES

DPI = 80
_MAX_POINTS = 3000
RATE_BIN_S = 0.5


def _plot(draw: Callable[..., str]) -> Callable[..., str]:
    """Draw with titles at a fixed height: placing them automatically measures every axis
    decoration, a third of the drawing time."""

    @functools.wraps(draw)
    def wrapped(*args: Any) -> str:
        with matplotlib.rc_context({"axes.titley": 1.0}):
            return draw(*args)

    return wrapped


def _layout(fig: Figure, left_in: float = 0.8, hspace: float = 0.25, right_in: float = 0.2) -> None:
    """Fixed margins in inches: matplotlib's tight layout costs a whole extra draw."""
    w, h = fig.get_size_inches()
    fig.subplots_adjust(
        left=left_in / w, right=1 - right_in / w, bottom=0.55 / h, top=1 - 0.35 / h, hspace=hspace
    )


def _save(fig: Figure, out: Path) -> str:
    for ax in fig.axes:  # fewer ticks: each costs a few ms to lay out
        for axis in (ax.xaxis, ax.yaxis):
            if isinstance(axis.get_major_locator(), MaxNLocator):
                axis.get_major_locator().set_params(nbins=6)
    FigureCanvasAgg(fig)
    fig.savefig(out, dpi=DPI, pil_kwargs={"compress_level": 1})
    return out.name


_SUPERSCRIPT = str.maketrans(
    "-0123456789", "\u207b\u2070\u00b9\u00b2\u00b3\u2074\u2075\u2076\u2077\u2078\u2079"
)


def _decade(value: float, _pos: int | None = None) -> str:
    """A log axis' decade as 10 with a Unicode superscript, as matplotlib writes it with
    mathtext, whose parse each new figure redoes."""
    exponent = np.log10(value) if value > 0 else np.nan
    if not np.isfinite(exponent) or abs(exponent - round(exponent)) > 1e-9:
        return ""
    return "10" + str(round(exponent)).translate(_SUPERSCRIPT)


def _thin(n: int) -> slice:
    return slice(None, None, max(1, n // _MAX_POINTS))


def _empty(ax, what: str) -> None:
    ax.text(0.5, 0.5, what, ha="center", va="center", transform=ax.transAxes, color="grey")


def _span(data: EpisodeData) -> float:
    ends = [float(t[-1]) for t in data.capture_s.values() if t.size]
    return max(ends, default=1.0)


@_plot
def rates(data: EpisodeData, out: Path) -> str:
    """Samples per second of every stream, in 0.5 s bins of capture time (log scale: a 1 kHz
    board and a 30 fps camera on one plot; an empty bin sits at the bottom, at 0.5 Hz)."""
    fig = Figure(figsize=(11, 3.6))
    ax = fig.add_subplot()
    span = max(_span(data), 1e-3)
    edges = np.append(np.arange(0.0, span, RATE_BIN_S), span)  # the last bin may be short
    top = 1.0
    for topic, t in data.capture_s.items():
        if topic == DIAGNOSTICS:
            continue
        hz = np.histogram(t, edges)[0] / np.diff(edges)
        top = max(top, float(hz.max()))
        ax.stairs(np.maximum(hz, 0.5), edges, label=topic, lw=1.2, baseline=None)
    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(FuncFormatter(_decade))
    ax.set_ylim(0.4, top * 3)
    ax.set(xlabel="capture time (s from start)", ylabel="Hz", title="stream rates")
    ax.legend(fontsize=7, ncol=4, loc="upper right")
    ax.grid(alpha=0.3)
    _layout(fig)
    return _save(fig, out)


def _bars(ax, rects: list[tuple[float, float, float, float]], colors: list, **kw: Any) -> None:
    """Rectangles (x, width, y, height) as one collection drawn in order, as broken_barh
    draws them, without one collection (and its draw) per lane or window."""
    if rects:
        r = np.asarray(rects, float)
        x0, x1, y0, y1 = r[:, 0], r[:, 0] + r[:, 1], r[:, 2], r[:, 2] + r[:, 3]
        verts = np.stack([np.c_[x0, y0], np.c_[x0, y1], np.c_[x1, y1], np.c_[x1, y0]], axis=1)
        ax.add_collection(PolyCollection(verts, color=colors, **kw))


@_plot
def timeline(data: EpisodeData, out: Path) -> str:
    """Per stream: where samples arrived (grey), fault windows (red) and drops (marks)."""
    lanes = list(data.capture_s)
    for name in [*data.devices, *(f.stream for f in data.faults)]:
        if name not in lanes:
            lanes.append(name)
    fig = Figure(figsize=(11, 0.9 + 0.32 * max(1, len(lanes))))
    ax = fig.add_subplot()
    samples = []
    for i, topic in enumerate(lanes):
        t = data.capture_s.get(topic)
        if t is not None and t.size:
            cut = np.flatnonzero(np.diff(t) > 0.25) + 1  # a hole longer than a silence window
            for a in np.split(t, cut):
                samples.append((float(a[0]), max(float(a[-1] - a[0]), 0.01), i - 0.15, 0.3))
    _bars(ax, samples, ["0.75"])
    windows, colors = [], []
    for f in data.faults:
        i = lanes.index(f.stream)
        windows.append((f.start_s, max(f.end_s - f.start_s, 0.02), i - 0.35, 0.7))
        colors.append("tab:red" if f.kind != "device" else "tab:orange")
        if f.lost:
            ax.text(f.end_s, i + 0.38, f"{f.lost} lost", fontsize=7, color="tab:red")
    _bars(ax, windows, colors, alpha=0.8)
    for name, s in data.devices.items():
        d = np.diff(np.asarray(s.dropped, float), prepend=s.dropped[0] if s.dropped else 0)
        hit = np.flatnonzero(d > 0)
        if hit.size:
            i = lanes.index(name)
            ax.scatter(
                np.asarray(s.t)[hit],
                np.full(hit.size, i),
                marker="v",
                s=18 + 4 * np.sqrt(d[hit]),
                color="black",
                zorder=3,
            )
    ax.set_yticks(range(len(lanes)), lanes, fontsize=7)
    ax.set_ylim(-0.7, len(lanes) - 0.3)
    ax.set_xlim(0, _span(data))
    ax.invert_yaxis()
    title = "samples (grey), fault windows (red: data lost, orange: device), drops (triangles)"
    ax.set(xlabel="capture time (s from start)", title=title)
    ax.grid(axis="x", alpha=0.3)
    _layout(fig, left_in=1.9)
    return _save(fig, out)


@_plot
def clock(data: EpisodeData, out: Path) -> str:
    """Per stream, arrival minus estimated capture time (the clock fit's residual), and each
    device's fitted skew from /diagnostics."""
    fig = Figure(figsize=(11, 5.2))
    ax, sk = fig.subplots(2, 1, sharex=True, height_ratios=[2.2, 1])
    top = 1.0
    for topic, r in data.residual_ms.items():
        if topic == DIAGNOSTICS:  # stamped on arrival: no clock of its own
            continue
        t = data.capture_s[topic]
        k = _thin(t.size)
        ax.plot(t[k], r[k], ".", ms=2, label=topic)
        if r.size:
            top = max(top, float(np.percentile(r, 99.5)))
    ax.set_ylim(
        min(
            0.0,
            *(float(r.min()) for k, r in data.residual_ms.items() if r.size and k != DIAGNOSTICS),
        ),
        top * 1.3,
    )
    ax.set(ylabel="arrival - capture (ms)", title="clock fit: residual per stream")
    ax.legend(fontsize=7, ncol=3, markerscale=4, loc="upper right")
    ax.grid(alpha=0.3)
    drawn = False
    for name, s in data.devices.items():
        if any(s.skew_ppm):
            sk.plot(s.t, s.skew_ppm, lw=1.2, label=name)
            drawn = True
    if drawn:
        sk.legend(fontsize=7, ncol=4, loc="upper right")
    else:
        _empty(sk, "no device clock fit in /diagnostics")
    sk.set(xlabel="capture time (s from start)", ylabel="skew (ppm)")
    sk.grid(alpha=0.3)
    _layout(fig, hspace=0.12)
    return _save(fig, out)


@_plot
def touch(data: EpisodeData, out: Path) -> str:
    """Touch per finger over time."""
    fig = Figure(figsize=(11, 3.2))
    ax = fig.add_subplot()
    if data.touch.size:
        k = _thin(data.touch_t.size)
        for i, finger in enumerate(FINGERS):
            ax.plot(data.touch_t[k], data.touch[k, i], lw=1, label=finger)
        ax.legend(fontsize=8, ncol=5, loc="upper right")
    else:
        _empty(ax, "no touch stream in this episode")
    ax.set(xlabel="capture time (s from start)", ylabel=data.touch_unit, title="touch per finger")
    ax.grid(alpha=0.3)
    _layout(fig)
    return _save(fig, out)


@_plot
def joints(data: EpisodeData, out: Path) -> str:
    """The 22 joint angles over time: one row each, coloured by where the angle lies in the
    joint's range (a heat map shows 22 joints at a glance, and one axes draws fast)."""
    fig = Figure(figsize=(11, 5.2))
    ax = fig.add_subplot()
    if data.joints.size:
        share = (data.joints - JOINT_LOWER) / (JOINT_UPPER - JOINT_LOWER)
        t = data.joints_t
        step = max(1, t.size // 1000)  # columns: ~1000 across the page
        im = ax.imshow(
            share[::step].T,
            aspect="auto",
            cmap="viridis",
            vmin=0,
            vmax=1,
            interpolation="nearest",
            extent=(float(t[0]), float(t[-1]), 21.5, -0.5),
        )
        cbar = fig.colorbar(im, ax=ax, pad=0.01, fraction=0.03)
        cbar.set_label("share of the joint's range", fontsize=8)
        for edge in np.cumsum([len(j) for j in FINGER_JOINTS])[:-1]:
            ax.axhline(edge - 0.5, color="white", lw=1.5)
    else:
        _empty(ax, "no joint stream")
    ax.set_yticks(range(len(JOINT_NAMES)), JOINT_NAMES, fontsize=7)
    ax.set_xlabel("capture time (s from start)")
    ax.set_title(f"joints: {data.joints_source} (lower limit 0, upper limit 1)")
    _layout(fig, left_in=1.3, right_in=0.55)
    return _save(fig, out)


@_plot
def milestones(data: EpisodeData, task: str, out: Path) -> str:
    """The task's milestones in order, those reached filled, with the episode's score."""
    assert data.milestones is not None
    kind, achieved, score = data.milestones
    keys = list(MILESTONES.get(task, {m: 0 for m in achieved}))
    fig = Figure(figsize=(11, 1.1 + 0.35 * len(keys)))
    ax = fig.add_subplot()
    worth = MILESTONES.get(task, {})
    for i, key in enumerate(keys):
        hit = key in achieved
        ax.barh(i, float(worth.get(key, 1)), color="tab:green" if hit else "0.85")
        ax.text(0.01, i, f"{key}: {'reached' if hit else 'not reached'}", va="center", fontsize=9)
    ax.set_yticks([])
    ax.invert_yaxis()
    ax.set_xlim(0, 1.05)
    shown = "-" if score is None else f"{score:g}"
    ax.set(xlabel="milestone score", title=f"{kind} milestones (score {shown})")
    _layout(fig, left_in=0.3)
    return _save(fig, out)
