"""`uvta-calibrate exo` and `fsr`: guided recordings from a live device or an episode.

The math lives in `uvta.calibration.exo` and `uvta.calibration.fsr`; the guide in
`uvta.calibration.guide`.
This module picks the source (the driver a rig file names, or an episode's stream and the
`--at` windows), runs the steps, and hands the result to the rig calibration file.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from uvta import outputs
from uvta.calibration.episode_io import Episode
from uvta.calibration.exo import REFERENCE_POSES, hold_angles, solve_exo
from uvta.calibration.fsr import GRAVITY, LoadStep, check_fsr
from uvta.calibration.guide import DeviceSource, EpisodeWindows, Step, parse_windows, run_steps
from uvta.hand import FINGERS, JOINT_NAMES
from uvta.rig_calibration import CalibrationError

Finish = Callable[[str, dict[str, Any], str], None]


def _rig_section(path: Path, name: str) -> Any:
    from uvta.capture.rig import RigFileError, load_rig

    try:
        rig = load_rig(path)
    except RigFileError as e:
        raise CalibrationError(str(e)) from None
    section = getattr(rig, name)
    if section is None:
        raise CalibrationError(f"--rig {path}: the rig file has no [{name}] section")
    return section


def _exo_source(args: argparse.Namespace) -> tuple[Any, str]:
    if args.episode is not None:
        poses = [n.strip() for n in args.poses.split(",") if n.strip()]
        known = [p.name for p in REFERENCE_POSES]
        unknown = [n for n in poses if n not in known]
        if unknown:
            raise CalibrationError(f"--poses: unknown {', '.join(unknown)}; use {', '.join(known)}")
        windows = parse_windows(args.at, poses)  # the command line first, then the file
        ep = Episode(args.episode)
        t, counts = ep.exo_counts()
        return EpisodeWindows(t, counts, windows), ep.input_id
    from uvta.capture.devices import exo_driver

    s = _rig_section(args.rig, "exo")
    device = DeviceSource(exo_driver(s, calibrated=False), lambda p: np.asarray(p.counts, np.int64))
    return device, f"live exo {s.interface}:{s.channel}"


def exo_guide(
    source: Any,
    pose_names: list[str],
    seconds: float,
    max_motion_deg: float,
    ask: Callable[[str], str] = input,
    say: Callable[[str], None] = print,
) -> dict[str, np.ndarray]:
    """Record each pose and return its held raw angles (22,) by pose name."""
    known = {p.name: p for p in REFERENCE_POSES}
    unknown = [n for n in pose_names if n not in known]
    if unknown:
        raise CalibrationError(f"--poses: unknown {', '.join(unknown)}; use {', '.join(known)}")
    steps = [Step(n, known[n].instruction) for n in pose_names]

    def still(counts: np.ndarray) -> str | None:
        _, spread = hold_angles(counts)
        j = int(np.argmax(spread))
        if np.degrees(spread[j]) > max_motion_deg:
            return f"the hand moved ({JOINT_NAMES[j]} varied {np.degrees(spread[j]):.1f} deg)"
        return None

    held = run_steps(steps, source, seconds, still, ask, say)
    return {name: hold_angles(counts)[0] for name, counts in held.items()}


def exo_command(args: argparse.Namespace, finish: Finish) -> int:
    """Run the exo calibration and store it."""
    source, input_id = _exo_source(args)
    try:
        measured = exo_guide(
            source,
            [n.strip() for n in args.poses.split(",") if n.strip()],
            args.seconds,
            args.max_motion,
        )
    finally:
        if isinstance(source, DeviceSource):
            source.close()
    res = solve_exo(measured)
    worst = np.degrees(np.max(np.abs(res.residual)))
    print(f"exo zeros and directions from {len(res.poses)} poses; worst fit {worst:.1f} deg")
    for w in res.warnings:
        print(f"WARNING: {w}")
    max_fit = getattr(args, "max_fit", 180.0)
    if worst > max_fit and not getattr(args, "accept_fit", False):
        raise CalibrationError(
            f"worst joint off by {worst:.1f} deg, above --max-fit {max_fit:g}: check the --at "
            "windows or hold the poses again, or pass --accept-fit; nothing written"
        )
    if args.exo_toml:
        outputs.write_text(args.exo_toml, res.calibration().toml_text())
        print(f"wrote {args.exo_toml} (the [exo] calibration file the driver reads)")
    finish("exo", res.to_dict(), input_id)
    return 0


def _fsr_source(args: argparse.Namespace) -> tuple[Any, str]:
    if args.episode is not None:
        steps = ["rest", *(f.strip() for f in args.fingers.split(",") if f.strip() in FINGERS)]
        windows = parse_windows(args.at, steps)  # the command line first, then the file
        ep = Episode(args.episode)
        t, counts = ep.fsr_counts()
        return EpisodeWindows(t, counts, windows), ep.input_id
    from uvta.capture.devices import fsr_driver

    s = _rig_section(args.rig, "fsr")
    driver = fsr_driver(s)
    return DeviceSource(
        driver, lambda p: np.asarray(p.counts, dtype=np.int64)
    ), f"live fsr {s.port}"


def fsr_command(args: argparse.Namespace, finish: Finish) -> int:
    """Run the FSR check and store it."""
    fingers = [f.strip() for f in args.fingers.split(",") if f.strip()]
    bad = [f for f in fingers if f not in FINGERS]
    if bad:
        raise CalibrationError(f"--fingers: unknown {', '.join(bad)}; use {', '.join(FINGERS)}")
    grams = args.load_grams
    steps = [Step("rest", "keep every fingertip free, touching nothing")]
    steps += [Step(f, f"hand palm up, rest the {grams:g} g weight on the {f} pad") for f in fingers]
    source, input_id = _fsr_source(args)
    try:
        got = run_steps(steps, source, args.seconds, lambda c: None)
    finally:
        if isinstance(source, DeviceSource):
            source.close()
    if "rest" not in got:
        raise CalibrationError("fsr: the rest step is needed (skipped)")
    load_n = grams / 1000 * GRAVITY
    loads = [LoadStep(f, FINGERS.index(f), load_n, got[f]) for f in fingers if f in got]
    res = check_fsr(got["rest"], loads)
    print(f"FSR: rest levels of 20 channels, {len(loads)} loaded pads ({grams:g} g)")
    for name, problems in res.flags.items():
        if problems != ["not loaded"]:
            print(f"  {name}: {', '.join(problems)}")
    if res.bad_channels:
        print(f"WARNING: dead or saturated taxels: {', '.join(res.bad_channels)}")
    finish("fsr", res.to_dict(), input_id)
    return 0
