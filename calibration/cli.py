"""`uvta-calibrate`: the calibrations a lab runs when it sets up a rig.

Every subcommand updates its own section of the rig's calibration file (`--rig-calibration`,
JSON) and keeps the others; `uvta-capture --calibration FILE` embeds that file in episodes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

import numpy as np

from uvta import outputs
from uvta.calibration import report
from uvta.calibration.charuco import BoardDetector, BoardSpec, DetectionConfig
from uvta.calibration.chessboard import ChessboardDetector, ChessboardSpec
from uvta.calibration.devices import exo_command, fsr_command
from uvta.calibration.extrinsics import HandEyeConfig, load_transform, wrist_transforms
from uvta.calibration.intrinsics import (
    CELL_NAMES,
    IntrinsicsConfig,
    default_max_rms,
    load_intrinsics,
)
from uvta.calibration.pairing import PairingConfig
from uvta.calibration.pipeline import PointsInput, run_extrinsics, run_intrinsics
from uvta.calibration.sharpness import SharpnessLimits, fraction_arg, ratio_arg
from uvta.numbers import NumberError, check_number
from uvta.outputs import OutputError
from uvta.rig_calibration import CalibrationError, update_section

DEFAULT_FILE = Path("rig-calibration.json")
_REPORT_HELP = "also write an HTML report (coverage, per-view errors, residuals, rejections)"


def _board_args(p: argparse.ArgumentParser, patterns: bool = False) -> None:
    b = BoardSpec()
    g = p.add_argument_group("board (as printed)")
    if patterns:
        g.add_argument(
            "--pattern",
            choices=("charuco", "chessboard"),
            default="charuco",
            help="the board: ChArUco, or a plain chessboard, all of it in every view (charuco)",
        )
    g.add_argument(
        "--squares-x", type=int, default=b.squares_x, help=f"squares across ({b.squares_x})"
    )
    g.add_argument(
        "--squares-y",
        type=int,
        default=b.squares_y,
        help=f"squares down ({b.squares_y}); 9 x 7 squares are 8 x 6 inner corners",
    )
    g.add_argument("--square", type=float, default=b.square, help=f"square side, m ({b.square})")
    g.add_argument(
        "--marker", type=float, default=b.marker, help=f"ChArUco marker side, m ({b.marker})"
    )
    g.add_argument(
        "--dictionary", default=b.dictionary, help=f"ChArUco ArUco dictionary ({b.dictionary})"
    )
    g.add_argument(
        "--min-corners-fraction",
        type=float,
        default=0.4,
        help="views with fewer of the board's corners are partial (0.4)",
    )
    limits = SharpnessLimits()
    g.add_argument(
        "--max-edge-width",
        type=fraction_arg,
        default=limits.max_fraction,
        metavar="FRACTION",
        help="views whose edges are wider than this fraction of a square (as imaged) are "
        f"blurred; the same at any resolution ({limits.max_fraction:g})",
    )
    g.add_argument(
        "--max-edge-width-ratio",
        type=ratio_arg,
        default=limits.max_ratio,
        metavar="RATIO",
        help="views whose edges are more than this many times as wide as the set's median "
        f"(or beyond the set's own spread, if wider) are blurred ({limits.max_ratio:g})",
    )


def _detector(args: argparse.Namespace) -> BoardDetector | ChessboardDetector:
    sharpness = SharpnessLimits(args.max_edge_width, args.max_edge_width_ratio)
    cfg = DetectionConfig(args.min_corners_fraction, sharpness=sharpness)
    if getattr(args, "pattern", "charuco") == "chessboard":
        return ChessboardDetector(ChessboardSpec(args.squares_x, args.squares_y, args.square), cfg)
    spec = BoardSpec(args.squares_x, args.squares_y, args.square, args.marker, args.dictionary)
    return BoardDetector(spec, cfg)


def _out_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, help="also write the result to this JSON file")
    p.add_argument(
        "--force", action="store_true", help="let --out replace an existing file (never an episode)"
    )


def build_parser() -> argparse.ArgumentParser:
    """The command line of uvta-calibrate."""
    p = argparse.ArgumentParser(
        prog="uvta-calibrate",
        description="Calibrate the glove rig: wrist camera intrinsics, camera/tracker "
        "extrinsics, exoskeleton encoders and FSR taxels. Results go to one calibration file "
        "per rig; each subcommand replaces its own section.",
    )
    p.add_argument(
        "--rig-calibration",
        type=Path,
        default=DEFAULT_FILE,
        help=f"the rig's calibration file to update ({DEFAULT_FILE})",
    )
    sub = p.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)  # --rig-calibration after the command too
    common.add_argument(
        "--rig-calibration",
        type=Path,
        default=argparse.SUPPRESS,
        help="the rig's calibration file to update",
    )

    s = sub.add_parser(
        "intrinsics",
        parents=[common],
        help="fisheye intrinsics from views of a ChArUco board or chessboard",
        description="Fisheye (Kannala-Brandt) intrinsics from views of a ChArUco board or a "
        "chessboard, or from corner correspondences found by any detector (--points). "
        "Prints the fit rms, the rms before gross corner errors were dropped, and a k-fold "
        "held-out error (how well the result predicts views it did not see).",
    )
    src = s.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--images", type=Path, metavar="DIR", help="folder of PNG/JPEG views of the board"
    )
    src.add_argument(
        "--episode", type=Path, metavar="FILE", help="a recorded episode (.mcap) of the board"
    )
    src.add_argument(
        "--points",
        type=Path,
        metavar="FILE",
        help="corners from another detector: OpenCV FileStorage XML/YAML (one node of "
        "pixels per view) or JSON {image_size, views: [{name, image_points, object_points}]}",
    )
    _board_args(s, patterns=True)
    g = s.add_argument_group("with --points")
    g.add_argument(
        "--object-points",
        type=Path,
        metavar="FILE",
        help="board points (FileStorage, one node per view or one for all; default: the "
        "inner-corner grid of --squares-x/--squares-y/--square, row by row)",
    )
    g.add_argument("--image-size", metavar="WxH", help="image size, when the file lacks it")
    _out_args(s)
    s.add_argument("--report", type=Path, metavar="FILE.html", help=_REPORT_HELP)
    s.add_argument(
        "--max-rms",
        type=float,
        help="refuse a worse fit, px (default: 1 px per 1000 px of image diagonal, at least 1)",
    )
    s.add_argument(
        "--accept-fit", action="store_true", help="store the result even above --max-rms"
    )
    s.add_argument("--focal-guess", type=float, help="rough focal length, px (default: searched)")
    s.add_argument("--max-views", type=int, default=40, help="views used at most (40)")
    s.add_argument(
        "--folds", type=int, default=4, help="k of the k-fold held-out error, 0 for none (4)"
    )

    s = sub.add_parser(
        "extrinsics",
        parents=[common],
        help="camera-to-tracker and the wrist frame (hand-eye)",
        description="Camera-to-tracker and board-to-reference (hand-eye, AX = ZB) from an "
        "episode of the board fixed on the table and the wrist moving around it; the wrist "
        "frame is then set so that camera-to-wrist equals the robot's camera-to-ee.",
    )
    s.add_argument(
        "--episode",
        type=Path,
        required=True,
        help="episode: board fixed on the table, wrist moving around it",
    )
    s.add_argument(
        "--robot-camera-to-ee",
        type=Path,
        required=True,
        help="JSON/TOML with the robot's 4x4 ee_T_camera: its camera's optical frame "
        "(OpenCV: x right, y down, z forward) in its end-effector frame, m",
    )
    s.add_argument(
        "--intrinsics",
        type=Path,
        help="intrinsics JSON (default: the rig calibration's intrinsics)",
    )
    _board_args(s)
    _out_args(s)
    s.add_argument("--report", type=Path, metavar="FILE.html", help=_REPORT_HELP)
    s.add_argument("--max-views", type=int, default=80, help="views used at most (80)")
    s.add_argument("--max-gap", type=float, default=0.05, help="tracker gap allowed, s (0.05)")
    s.add_argument("--max-speed", type=float, default=0.05, help="wrist speed allowed, m/s (0.05)")
    s.add_argument(
        "--max-rate", type=float, default=10.0, help="wrist turn rate allowed, deg/s (10)"
    )
    s.add_argument(
        "--max-residual", type=float, default=5.0, help="refuse a worse rms pose residual, mm (5)"
    )
    s.add_argument(
        "--accept-fit", action="store_true", help="store the result even above --max-residual"
    )

    for name, what in (
        ("exo", "exoskeleton encoder zeros and directions from reference poses"),
        ("fsr", "FSR rest levels and a gain check with a known weight"),
    ):
        s = sub.add_parser(
            name,
            parents=[common],
            help=what,
            description=f"{what[0].upper()}{what[1:]}: guided from a live device (--rig, "
            "Enter per step) or from the windows of a recorded episode (--episode with one "
            "--at per step).",
        )
        src = s.add_mutually_exclusive_group(required=True)
        src.add_argument("--episode", type=Path, help="read the stream of a recorded episode")
        src.add_argument("--rig", type=Path, help="rig TOML: read the live device it names")
        s.add_argument(
            "--at",
            action="append",
            default=[],
            metavar="STEP=START[:END]",
            help="with --episode: seconds into the stream where a step is held",
        )
        s.add_argument("--seconds", type=float, default=2.0, help="recording per step, s (2)")
        if name == "exo":
            s.add_argument(
                "--poses",
                default="flat,fist,spread,thumb_in",
                help="poses to hold (flat,fist,spread,thumb_in)",
            )
            s.add_argument("--exo-toml", type=Path, help="also write the driver's exo TOML here")
            s.add_argument(
                "--force",
                action="store_true",
                help="let --exo-toml replace an existing file (never an episode)",
            )
            s.add_argument(
                "--max-fit",
                type=float,
                default=20.0,
                help="refuse a fit whose worst joint is further off, deg (20)",
            )
            s.add_argument(
                "--accept-fit", action="store_true", help="store the result even above --max-fit"
            )
            s.add_argument(
                "--max-motion",
                type=float,
                default=2.0,
                help="joint spread allowed while holding a pose, deg (2)",
            )
        else:
            s.add_argument("--load-grams", type=float, default=200.0, help="the weight, g (200)")
            s.add_argument(
                "--fingers",
                default="thumb,index,middle,ring,little",
                help="pads to load in turn (thumb,index,middle,ring,little)",
            )
    for name, plugin in _plugins().items():
        s = sub.add_parser(name, help=plugin.help, description=plugin.description)
        plugin.configure(s)
    return p


def _plugins() -> dict[str, Any]:
    """Subcommands other rooms offer (entry-point group `uvta.calibrate`), by name."""
    found = {}
    for ep in entry_points(group="uvta.calibrate"):
        try:
            found[ep.name] = ep.load()
        except ImportError:  # that room is not installed: its subcommand is simply absent
            continue
    return found


def _print_intrinsics(res: Any) -> None:
    K, D = res.K, res.D
    n = sum(v["corners"] for v in res.per_view)
    held = res.held_out
    print(
        f"fisheye intrinsics from {res.views_used} views: rms {res.rms_px:.3f} px over "
        f"{n - res.corners_dropped} of {n} corners (robust fit of all: {res.robust_rms_px:.3f} "
        f"px, noise sigma {res.robust_sigma_px:.3f} px per axis)"
    )
    if held is not None:
        print(f"  held-out error ({held.folds}-fold by view): {held.rms_px:.3f} px")
    print(
        f"  fx {K[0, 0]:.2f}  fy {K[1, 1]:.2f}  cx {K[0, 2]:.2f}  cy {K[1, 2]:.2f}  "
        f"D [{', '.join(f'{d:.5f}' for d in D)}]"
    )
    print(f"  solver: {res.solver}")
    reasons: dict[str, int] = {}
    for r in res.rejected:
        key = r["reason"].split(":")[0]
        reasons[key] = reasons.get(key, 0) + 1
    if reasons:
        soft = (
            " (a soft set keeps them with a larger --max-edge-width-ratio or --max-edge-width)"
            if "blurred" in reasons
            else ""
        )
        print("  rejected: " + ", ".join(f"{k} {v}" for k, v in reasons.items()) + soft)
    print("  corners per image region:")
    for names, row in zip(CELL_NAMES, res.coverage, strict=True):
        print("   " + "".join(f"{n:>14} {int(c):4d}" for n, c in zip(names, row, strict=True)))


def _intrinsics(args: argparse.Namespace) -> int:
    if args.folds < 0 or args.folds == 1:
        raise CalibrationError(f"--folds {args.folds}: give 0 (none) or at least 2")
    cfg = IntrinsicsConfig(focal_guess_px=args.focal_guess, folds=args.folds)
    points = None
    if args.points is not None:
        points = PointsInput(args.points, args.object_points, args.image_size)
    elif args.object_points is not None or args.image_size is not None:
        raise CalibrationError("--object-points and --image-size go with --points only")
    detector = _detector(args)
    res, input_id = run_intrinsics(detector, args.images, args.episode, cfg, args.max_views, points)
    _print_intrinsics(res)
    if args.report is not None:
        report.intrinsics_report(res, args.report, input_id, args.force)
    for w in res.warnings:
        print(f"WARNING: {w}", file=sys.stderr)
    max_rms = args.max_rms if args.max_rms is not None else default_max_rms(res.image_size)
    if res.rms_px > max_rms and not args.accept_fit:
        w, h = res.image_size
        said = "--max-rms" if args.max_rms is not None else f"the default --max-rms for {w}x{h}"
        raise CalibrationError(
            f"rms {res.rms_px:.2f} px is above {said} {max_rms:.2f}: check the board flags "
            "and the worst views (--out lists them), or pass --accept-fit; nothing written"
        )
    doc = {**res.to_dict(), "max_rms_px": max_rms, "board": detector.spec.to_dict()}
    _finish(args, "intrinsics", doc, input_id)
    return 0


def _extrinsics(args: argparse.Namespace) -> int:
    ee_T_camera = load_transform(args.robot_camera_to_ee)
    K, D, size = load_intrinsics(args.intrinsics or args.rig_calibration)
    pairing = PairingConfig(args.max_gap, args.max_speed, args.max_rate)
    run = run_extrinsics(
        _detector(args), args.episode, K, D, size, pairing, HandEyeConfig(), args.max_views
    )
    if args.report is not None:
        report.extrinsics_report(run, size, args.report, args.force)
    res = run.result
    d = res.to_dict()
    print(
        f"hand-eye from {d['views_used']} views of {run.frames} frames "
        f"(rejected: {', '.join(f'{k} {v}' for k, v in run.rejected.most_common()) or 'none'})"
    )
    print(
        f"  pose residual rms {d['residual_mm']['rms']:.2f} mm (max {d['residual_mm']['max']:.2f})"
        f", {d['residual_deg']['rms']:.3f} deg (max {d['residual_deg']['max']:.3f}); "
        f"reprojection rms {d['reprojection_px']['rms']:.2f} px"
    )
    print("  cross-checks (difference from the refined solution):")
    for name, c in res.cross_checks.items():
        print(f"    {name:36s} {c['rotation_deg']:7.3f} deg {c['translation_mm']:7.2f} mm")
    for w in res.warnings:
        print(f"WARNING: {w}", file=sys.stderr)
    if d["residual_mm"]["rms"] > args.max_residual and not args.accept_fit:
        raise CalibrationError(
            f"pose residual rms {d['residual_mm']['rms']:.1f} mm is above --max-residual "
            f"{args.max_residual}: check the intrinsics and the board flags, or pass --accept-fit; "
            "nothing written"
        )
    wrist_T_tracker, wrist_T_camera = wrist_transforms(res.tracker_T_camera, ee_T_camera)
    d.update(
        robot_ee_T_camera=ee_T_camera.tolist(),
        wrist_T_tracker=wrist_T_tracker.tolist(),
        reference_spread={"mm": run.reference_spread[0], "deg": run.reference_spread[1]},
        board=_detector(args).spec.to_dict(),
    )
    transforms = {"wrist_T_tracker": wrist_T_tracker, "wrist_T_camera": wrist_T_camera}
    input_id = f"{run.input_id}; robot {args.robot_camera_to_ee.name}"
    _finish(args, "extrinsics", d, input_id, transforms)
    return 0


def _finish(
    args: argparse.Namespace,
    section: str,
    result: dict[str, Any],
    input_id: str,
    transforms: dict[str, np.ndarray] | None = None,
) -> None:
    if getattr(args, "out", None):
        outputs.write_text(args.out, json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.out}")
    try:
        doc = update_section(args.rig_calibration, section, result, input_id, transforms)
    except OSError as e:
        raise CalibrationError(
            f"--rig-calibration {args.rig_calibration}: cannot write ({e.strerror or e})"
        ) from None
    print(f"updated {args.rig_calibration} [{section}] (calibration id {doc['calibration_id']})")
    if "wrist_T_tracker" not in doc:
        print("  (run uvta-calibrate extrinsics too: capture needs the wrist transforms)")


def _finish_for_devices(args: argparse.Namespace) -> Callable[..., None]:
    return lambda section, result, input_id: _finish(args, section, result, input_id)


#: Numbers of each subcommand: flag -> (attribute, low, high, low excluded).
_NUMBERS = {
    "--max-rms": ("max_rms", 0, 1000, True),
    "--focal-guess": ("focal_guess", 0, 1e6, True),
    "--max-views": ("max_views", 3, 100000, False),
    "--max-gap": ("max_gap", 0, 10, True),
    "--max-speed": ("max_speed", 0, 10, True),
    "--max-rate": ("max_rate", 0, 3600, True),
    "--max-residual": ("max_residual", 0, 1000, True),
    "--max-motion": ("max_motion", 0, 180, True),
    "--max-fit": ("max_fit", 0, 180, True),
    "--seconds": ("seconds", 0, 600, True),
    "--load-grams": ("load_grams", 0, 100000, True),  # up to 100 kg
    "--square": ("square", 0, 10, True),
    "--marker": ("marker", 0, 10, True),
    "--squares-x": ("squares_x", 2, 1000, False),
    "--squares-y": ("squares_y", 2, 1000, False),
    "--min-corners-fraction": ("min_corners_fraction", 0, 1, True),
    "--max-edge-width": ("max_edge_width", 0, 1000, True),
}


def _check_args(args: argparse.Namespace) -> None:
    """Numbers in range and every output writable, before any solve (one-line errors)."""
    for flag, (attr, low, high, low_open) in _NUMBERS.items():
        check_number(flag, getattr(args, attr, None), low, high, low_open=low_open)
    if getattr(args, "marker", None) is not None and args.marker >= args.square:
        raise CalibrationError(f"--marker {args.marker}: must be smaller than --square")
    inputs = [getattr(args, a, None) for a in ("episode", "images", "points", "intrinsics")]
    inputs += [getattr(args, a, None) for a in ("object_points", "robot_camera_to_ee", "rig")]
    inputs = [i for i in inputs if i is not None]
    rig = outputs.check_output(args.rig_calibration, "--rig-calibration", force=True, inputs=inputs)
    if rig.exists() and not os.access(rig, os.W_OK):
        raise CalibrationError(
            f"--rig-calibration {rig}: is read-only; make it writable or name another file"
        )
    for flag in ("out", "exo_toml", "report"):
        path = getattr(args, flag, None)
        if path is not None:
            outputs.check_output(path, f"--{flag.replace('_', '-')}", args.force, [*inputs, rig])


def main(argv: list[str] | None = None) -> int:
    """Entry point of `uvta-calibrate`."""
    args = build_parser().parse_args(argv)
    commands: dict[str, Callable[[argparse.Namespace], int]] = {
        "intrinsics": _intrinsics,
        "extrinsics": _extrinsics,
        "exo": lambda a: exo_command(a, _finish_for_devices(a)),
        "fsr": lambda a: fsr_command(a, _finish_for_devices(a)),
    }
    from uvta.drivers.base import DeviceError

    plugins = _plugins()
    if args.command in plugins:
        try:
            return plugins[args.command].run(args)
        except (OutputError, NumberError) as e:
            print(f"uvta-calibrate {args.command}: error: {e}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print(f"uvta-calibrate {args.command}: stopped; nothing written", file=sys.stderr)
            return 130

    try:
        _check_args(args)
        return commands[args.command](args)
    except (CalibrationError, DeviceError, OutputError, NumberError) as e:
        print(f"uvta-calibrate {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"uvta-calibrate {args.command}: stopped; nothing written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
