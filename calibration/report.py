"""`uvta-calibrate intrinsics|extrinsics ... --report FILE.html`: one offline HTML file a camera
person can read at a glance: where the board's corners fell in the image (and the cells they
missed), each view's error with the outliers marked, the held-out error, the residual vectors,
the lens model, and what was rejected and why. Plots are matplotlib PNGs inlined as data URIs,
so the file opens anywhere without its neighbours.
"""

from __future__ import annotations

import base64
import html
import io
import re
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from uvta import outputs
from uvta.calibration.intrinsics import CELL_NAMES, IntrinsicsConfig, IntrinsicsResult
from uvta.calibration.pipeline import ExtrinsicsRun
from uvta.html_page import html_page
from uvta.rig_calibration import CalibrationError

_OUTLIER = re.compile(r"outlier: ([0-9.]+)")


def _png(fig: Figure) -> str:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    data = base64.b64encode(buf.getvalue()).decode()
    return f'<img class="plot" src="data:image/png;base64,{data}" alt="">'


def _e(x: object) -> str:
    return html.escape(str(x))


def _coverage(corners: list[np.ndarray], grid: np.ndarray, size: tuple[int, int]) -> str:
    """Every corner over the image, the 3x3 cells shaded by how many corners fell in them."""
    w, h = size
    fig = Figure(figsize=(8, 8 * h / w + 0.6))
    ax = fig.add_subplot()
    ax.imshow(
        grid,
        extent=(0, w, h, 0),
        cmap="Greens",
        alpha=0.45,
        vmin=0,
        vmax=max(1.0, float(grid.max())),
    )
    for pts in corners:
        ax.plot(pts[:, 0], pts[:, 1], ".", ms=2)
    need = max(4.0, IntrinsicsConfig().min_cell_share * grid.sum())  # coverage_warning's rule
    for r in range(3):
        for c in range(3):
            low = grid[r, c] < need
            ax.text(
                (c + 0.5) * w / 3,
                (r + 0.5) * h / 3,
                f"{CELL_NAMES[r][c]}\n{int(grid[r, c])}{'  (gap)' if low else ''}",
                ha="center",
                va="center",
                fontsize=9,
                color="tab:red" if low else "black",
                weight="bold" if low else None,
            )
    for k in (1, 2):
        ax.axvline(k * w / 3, color="0.5", lw=0.8)
        ax.axhline(k * h / 3, color="0.5", lw=0.8)
    ax.set(xlim=(0, w), ylim=(h, 0), title=f"corner coverage ({w}x{h} px, corners per cell)")
    fig.tight_layout()
    return _png(fig)


def _bars(
    names: list[str],
    values: list[float],
    outliers: list[tuple[str, float]],
    unit: str,
    title: str,
    held_out: float | None = None,
) -> str:
    """Per-view error bars, the views left out as outliers in red after them."""
    labels = names + [n for n, _ in outliers]
    vals = values + [v for _, v in outliers]
    fig = Figure(figsize=(11, 3.8))
    ax = fig.add_subplot()
    colors = ["tab:blue"] * len(names) + ["tab:red"] * len(outliers)
    ax.bar(range(len(vals)), vals, color=colors)
    if values:
        ax.axhline(float(np.median(values)), color="0.3", ls="--", lw=1, label="median (used)")
    if held_out is not None:
        ax.axhline(held_out, color="tab:orange", lw=1.5, label=f"held-out rms {held_out:.3f}")
    if outliers:
        ax.bar([], [], color="tab:red", label="outlier (left out)")
    ax.set_xticks(range(len(vals)), labels, rotation=90, fontsize=6)
    ax.set(ylabel=unit, title=title)
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def _vectors(
    corners: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]],
    size: tuple[int, int],
    title: str,
) -> str:
    """Each corner's residual as an arrow, magnified so the pattern shows; dropped in red."""
    pts = np.concatenate([c[0] for c in corners]) if corners else np.zeros((0, 2))
    err = np.concatenate([c[1] for c in corners]) if corners else np.zeros((0, 2))
    keep = (
        np.concatenate([np.ones(len(c[0]), bool) if c[2] is None else c[2] for c in corners])
        if corners
        else np.zeros(0, bool)
    )
    w, h = size
    mag = np.linalg.norm(err[keep], axis=1) if keep.any() else np.ones(1)
    scale = 0.04 * max(w, h) / max(float(np.percentile(mag, 95)), 1e-6)
    fig = Figure(figsize=(8, 8 * h / w + 0.6))
    ax = fig.add_subplot()
    for sel, color, label in ((keep, "tab:blue", "corner"), (~keep, "tab:red", "dropped")):
        if sel.any():
            ax.quiver(
                pts[sel, 0],
                pts[sel, 1],
                err[sel, 0] * scale,
                -err[sel, 1] * scale,
                color=color,
                angles="xy",
                scale_units="xy",
                scale=1,
                width=0.002,
                label=f"{label} ({sel.sum()})",
            )
    ax.set(xlim=(0, w), ylim=(h, 0), title=f"{title} (arrows x{scale:.0f})")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return _png(fig)


def _table(rows: list[tuple[str, Any]]) -> str:
    return (
        "<table>"
        + "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows)
        + ("</table>")
    )


def _rejected(items: list[tuple[str, str]]) -> str:
    if not items:
        return "<p>none</p>"
    return _table(items)


def _warnings(warnings: list[str]) -> str:
    return "".join(f'<p class="warning"><b>WARNING</b>: {_e(w)}</p>' for w in warnings)


def _write(path: Path, text: str, force: bool) -> None:
    if path.suffix.lower() not in (".html", ".htm"):
        raise CalibrationError(f"--report {path}: name an .html file to write")
    outputs.check_output(path, "--report", force)  # the one output rule
    outputs.write_text(path, text)
    print(f"wrote {path}")


def intrinsics_report(res: IntrinsicsResult, path: Path, input_id: str, force: bool) -> None:
    """Write the intrinsics report for `res` to `path` (refuses an existing file without
    `force`)."""
    K, D = res.K, res.D.reshape(-1)
    held = res.held_out
    n = sum(v["corners"] for v in res.per_view)
    lens = [
        ("input", input_id),
        ("model", "Kannala-Brandt fisheye (cv2.fisheye): K + k1..k4"),
        ("image size", f"{res.image_size[0]} x {res.image_size[1]} px"),
        ("fx, fy", f"{K[0, 0]:.2f}, {K[1, 1]:.2f} px"),
        ("cx, cy", f"{K[0, 2]:.2f}, {K[1, 2]:.2f} px"),
        ("k1..k4", ", ".join(f"{d:.5f}" for d in D)),
        ("views used", res.views_used),
        ("fit rms", f"{res.rms_px:.3f} px over {n - res.corners_dropped} of {n} corners"),
        ("robust rms (all corners)", f"{res.robust_rms_px:.3f} px"),
        ("noise sigma per axis", f"{res.robust_sigma_px:.3f} px"),
        (
            "held-out rms",
            "not computed"
            if held is None
            else f"{held.rms_px:.3f} px ({held.folds}-fold by view; per fold "
            f"{', '.join(f'{x:.3f}' for x in held.per_fold_px)})",
        ),
        ("solver", res.solver),
    ]
    outliers = [
        (r["view"], float(m.group(1))) for r in res.rejected if (m := _OUTLIER.match(r["reason"]))
    ]
    body = (
        _warnings(res.warnings)
        + "<h2>Lens model and fit</h2>"
        + _table(lens)
        + "<h2>Corner coverage</h2>"
        + _coverage([c[0] for c in res.corners], res.coverage, res.image_size)
        + "<h2>Reprojection error per view</h2>"
        + _bars(
            [v["view"] for v in res.per_view],
            [v["rms_px"] for v in res.per_view],
            outliers,
            "rms (px)",
            "per-view rms, inlier corners",
            None if held is None else held.rms_px,
        )
        + "<h2>Residual vectors</h2>"
        + _vectors([(p, r, k) for p, r, k in res.corners], res.image_size, "corner residuals")
        + "<h2>Rejected views</h2>"
        + _rejected([(r["view"], r["reason"]) for r in res.rejected])
    )
    _write(path, html_page("Camera intrinsics", body), force)


def extrinsics_report(run: ExtrinsicsRun, size: tuple[int, int], path: Path, force: bool) -> None:
    """Write the hand-eye report for `run` to `path` (refuses an existing file without
    `force`)."""
    res = run.result
    d = res.to_dict()
    corners = [p for p, _ in res.corners]
    grid = np.zeros((3, 3))
    for p in corners:
        np.add.at(
            grid,
            (
                np.clip((p[:, 1] * 3 / size[1]).astype(int), 0, 2),
                np.clip((p[:, 0] * 3 / size[0]).astype(int), 0, 2),
            ),
            1,
        )
    fit = [
        ("input", run.input_id),
        ("model", "AX = ZB (cv2.calibrateRobotWorldHandEye), jointly refined"),
        ("views used", f"{d['views_used']} of {run.frames} frames"),
        (
            "pose residual",
            f"rms {d['residual_mm']['rms']:.2f} mm, max "
            f"{d['residual_mm']['max']:.2f} mm; rms {d['residual_deg']['rms']:.3f} "
            f"deg",
        ),
        ("reprojection", f"rms {d['reprojection_px']['rms']:.2f} px"),
        ("board scale", f"{res.board_scale:.4f} tracker m per board m"),
        ("tracker_T_camera", np.array2string(res.tracker_T_camera, precision=4)),
        *(
            (f"cross-check {k}", f"{c['rotation_deg']:.3f} deg, {c['translation_mm']:.2f} mm")
            for k, c in res.cross_checks.items()
        ),
    ]
    outliers = [
        (r["view"], float(m.group(1))) for r in res.rejected if (m := _OUTLIER.match(r["reason"]))
    ]
    rejected = [(r["view"], r["reason"]) for r in res.rejected]
    rejected += [(f"{k} (frames)", str(v)) for k, v in run.rejected.most_common()]
    body = (
        _warnings(res.warnings)
        + "<h2>Solution</h2>"
        + _table(fit)
        + "<h2>Corner coverage</h2>"
        + _coverage(corners, grid, size)
        + "<h2>Pose residual per view</h2>"
        + _bars(res.views, res.residual_mm.tolist(), outliers, "mm", "per-view pose residual")
        + "<h2>Reprojection error per view</h2>"
        + _bars(
            res.views,
            res.reprojection_px.tolist(),
            [],
            "rms (px)",
            "per-view corner reprojection (board placed by the trackers)",
        )
        + "<h2>Residual vectors</h2>"
        + _vectors([(p, r, None) for p, r in res.corners], size, "reprojection residuals")
        + "<h2>Rejected</h2>"
        + _rejected(rejected)
    )
    _write(path, html_page("Camera-to-tracker extrinsics", body), force)
