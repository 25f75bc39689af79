"""`uvta-calibrate sim-views` and `sim-episode`: calibration inputs with no hardware.

`sim-views DIR` renders ChArUco views through the simulated fisheye lens (good, blurred and
partial ones) for `uvta-calibrate intrinsics --images DIR`; `sim-episode FILE` writes a board
episode (the board fixed on the table, the wrist moving around it, both trackers) and the
robot camera transform for `uvta-calibrate intrinsics --episode` and `extrinsics`.

uvta-calibrate finds these through the `uvta.calibrate` entry-point group (pyproject.toml):
calibration/ sits below sim/ and never imports it.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

from uvta import outputs
from uvta.numbers import check_number


@dataclass(frozen=True)
class Subcommand:
    """A subcommand another room adds to uvta-calibrate: its help, flags and action."""

    help: str
    description: str
    configure: object  # Callable[[argparse.ArgumentParser], None]
    run: object  # Callable[[argparse.Namespace], int]


def _views_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", type=Path, metavar="DIR", help="new (or empty) folder for the images")
    p.add_argument("--views", type=int, default=18, help="good views of the board (18)")
    p.add_argument("--seed", type=int, default=0, help="picks the board poses and noise (0)")
    p.add_argument("--size", default="640x480", help="image size WxH (640x480)")


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise outputs.OutputError(f"--size {text!r}: expected WIDTHxHEIGHT, e.g. 640x480") from None
    check_number("--size width", w, 64, 4096)
    check_number("--size height", h, 64, 4096)
    return w, h


def _views(args: argparse.Namespace) -> int:
    from uvta.sim.calibration_views import SimConfig, simulate_views, write_images

    check_number("--views", args.views, 4, 200)
    check_number("--seed", args.seed, 0, 2**31 - 1)
    w, h = _size(args.size)
    folder = outputs.check_output_folder(args.dir, "DIR", can_force=False)
    views = simulate_views(SimConfig(width=w, height=h, views=args.views, seed=args.seed))
    paths = write_images(views, folder)
    print(f"wrote {len(paths)} views ({w}x{h}: {args.views} good, 2 blurred, 2 partial) to "
          f"{folder}; next: uvta-calibrate intrinsics --images {folder}")  # fmt: skip
    return 0


def _episode_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, metavar="FILE", help="the episode to write (.mcap)")
    p.add_argument(
        "--robot-camera",
        type=Path,
        metavar="JSON",
        help="where the robot's ee_T_camera goes (default: ee_T_camera.json beside FILE)",
    )
    p.add_argument("--seed", type=int, default=0, help="picks the motion and noise (0)")
    p.add_argument("--viewpoints", type=int, default=16, help="wrist viewpoints (16)")


def _episode(args: argparse.Namespace) -> int:
    from uvta.sim.calibration_episode import SimEpisodeConfig, sim_episode
    from uvta.sim.scene import WRIST_T_CAMERA

    check_number("--seed", args.seed, 0, 2**31 - 1)
    check_number("--viewpoints", args.viewpoints, 4, 200)
    if args.file.suffix != ".mcap":
        raise outputs.OutputError(f"FILE {args.file}: name a .mcap file, e.g. board.mcap")
    episode = outputs.check_output(args.file, "FILE")  # never replaces a file
    robot = args.robot_camera or episode.with_name("ee_T_camera.json")
    outputs.check_output(robot, "--robot-camera", inputs=[episode])
    tmp = episode.with_name(f".{episode.name}.writing")
    try:
        sim_episode(tmp, SimEpisodeConfig(viewpoints=args.viewpoints, seed=args.seed))
        tmp.replace(episode)
    finally:
        tmp.unlink(missing_ok=True)
    outputs.write_text(robot, json.dumps({"ee_T_camera": WRIST_T_CAMERA.tolist()}) + "\n")
    print(f"wrote {episode} and {robot}; next: uvta-calibrate intrinsics --episode {episode}, "
          f"then uvta-calibrate extrinsics --episode {episode} "
          f"--robot-camera-to-ee {robot}")  # fmt: skip
    return 0


SIM_VIEWS = Subcommand(
    help="simulated ChArUco views through the fisheye lens, for intrinsics --images",
    description="Render views of the default ChArUco board through the simulated fisheye "
    "lens into a new folder (PNG and JPEG), with 2 blurred and 2 partial views the checks "
    "reject: `uvta-calibrate intrinsics --images DIR` then runs with no camera.",
    configure=_views_args,
    run=_views,
)
SIM_EPISODE = Subcommand(
    help="a simulated board episode, for intrinsics --episode and extrinsics",
    description="Write a simulated calibration episode (the board fixed on the table, the "
    "wrist moving around it, both trackers, one stretch of lost tracking) and the robot "
    "camera transform beside it: `uvta-calibrate intrinsics --episode FILE` and "
    "`extrinsics --episode FILE --robot-camera-to-ee ee_T_camera.json` then run with no rig.",
    configure=_episode_args,
    run=_episode,
)
