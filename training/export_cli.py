"""`uvta-export lerobot`: archives -> a LeRobot dataset of the trainer's own frames."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from uvta.archive.reader import ArchiveError, open_episode
from uvta.training.cache import CachedEpisode, EpisodeCache, default_cache_dir
from uvta.training.dataset import EMBODIMENT_ID, DatasetError, load_episodes
from uvta.training.frames import FrameConfig
from uvta.training.lerobot_export import (
    EXPORT_FILE,
    DatasetWriter,
    ExportError,
    LeRobotEpisode,
    output_state,
    pick_codec,
)
from uvta.training.lerobot_features import VIDEO_KEY, numeric_features, span_frames
from uvta.training.streams import HUMAN, ROBOT
from uvta.training.vtpm import VtpmConfig
from uvta.version import software_version

ROBOT_TYPE = "sharpa_wave"  # both embodiments act through the Sharpa Wave hand's joints
HASH = "uvta/archive_hash"
LONGEST_S = 2048  # float32(j / fps) drifts past LeRobot's 1e-4 s tolerance from here on


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{value} must be positive")
    return value


MAX_IMAGE_PX = 1024  # a wrist image side beyond this is a typo, and one frame would not fit


def build_parser() -> argparse.ArgumentParser:
    """The command line of uvta-export."""
    p = argparse.ArgumentParser(
        prog="uvta-export",
        description="Export archives to another training format; the archives stay the "
        "source of truth.",
    )
    sub = p.add_subparsers(dest="format", required=True, metavar="FORMAT")
    lr = sub.add_parser(
        "lerobot",
        help="a LeRobot dataset (format v3.0)",
        description="Write the trainer's frames of one task as a LeRobot dataset (v3.0): "
        "the wrist camera as video, state (22 joints + wrist pose), touch (20 taxels), the "
        "31-D action, and per episode the archive it came from. Exporting again into the "
        "same folder appends only archives it does not hold yet.",
        epilog="Archives are processed once into the training cache (--cache), the same "
        "frames uvta-train reads. Unusable archives are skipped and degraded ones exported "
        "with a flag, each listed with the reason (--strict makes either an error).",
    )
    lr.add_argument("--archives", nargs="+", type=Path, required=True, metavar="DIR",
                    help="archive folders (or .mcap files)")  # fmt: skip
    lr.add_argument("--task", required=True, help="export this task's episodes")
    lr.add_argument("--out", type=Path, required=True, metavar="DIR", help="dataset folder")
    lr.add_argument("--prompt", metavar="TEXT",
                    help="the task text LeRobot policies see (default: --task)")  # fmt: skip
    lr.add_argument("--fps", type=_positive, default=30, help="frame rate (30)")
    lr.add_argument("--embodiment", choices=["human", "robot", "both"], default="both",
                    help="which episodes to export (both)")  # fmt: skip
    lr.add_argument("--image-size", type=_positive, default=224, metavar="PX",
                    help="square wrist image side, as the trainer's (224)")  # fmt: skip
    lr.add_argument("--cache", type=Path, help=f"processed-episode cache ({default_cache_dir()})")
    lr.add_argument("--workers", type=int, default=2, help="processes for new archives (2)")
    lr.add_argument("--strict", action="store_true",
                    help="a rejected or degraded archive is an error")  # fmt: skip
    lr.add_argument("--force", action="store_true",
                    help="replace the dataset at --out instead of appending to it (never a "
                         "folder of episodes)")  # fmt: skip
    return p


def _say(msg: str) -> None:
    print(msg, file=sys.stderr)


def _check_out(args: argparse.Namespace) -> bool:
    """Whether the dataset at --out is replaced (else created or appended to)."""
    out = args.out
    state = output_state(out)
    existing = next(p for p in (out.absolute(), *out.absolute().parents) if p.exists())
    if state == "file" or not existing.is_dir():
        raise ExportError(f"--out {out}: {existing} is a file; give a folder for the dataset")
    if state == "other":
        raise ExportError(f"--out {out} is a folder that holds no LeRobot dataset; give a new "
                          "or empty folder (--force does not delete it)")  # fmt: skip
    if state == "lerobot" and not args.force:
        raise ExportError(f"--out {out} holds a LeRobot dataset uvta-export did not write; "
                          "give another folder, or --force to replace it")  # fmt: skip
    resolved = out.resolve()
    for a in args.archives:
        if a.exists() and (a.resolve() == resolved or resolved in a.resolve().parents):
            raise ExportError(f"--out {out} holds the archives {a}; give a separate folder")
    return args.force and state != "new"


def _name(source: Path, roots: list[Path]) -> str:
    """The archive's path under the --archives folder it was found in."""
    for root in roots:
        if source == root:
            return source.name
        if root in source.parents:
            return source.relative_to(root).as_posix()
    return source.name


def _archive_columns(ep: CachedEpisode, cache: EpisodeCache, roots: list[Path]) -> dict:
    source = (ep.archive or Path(ep.meta["source"])).resolve()
    archive = open_episode(source)  # its metadata records only
    session, summary = archive.session, archive.summary
    cal = archive.calibration.get("calibration_id") or session.get("calibration_id") or ""
    return {
        "uvta/archive": _name(source, roots),
        HASH: cache.digest(source),
        "uvta/episode_id": str(ep.meta.get("episode_id", "")),
        "uvta/embodiment": ep.embodiment,
        "uvta/operator": session.get("operator", ""),
        "uvta/calibration_id": cal,
        "uvta/start_time": session.get("start_time", ""),
        "uvta/degraded": summary.get("degraded") == "true",
        "uvta/problems": summary.get("problems", ""),
        "uvta/notes": "; ".join(ep.meta.get("notes", [])),
    }


def _add_archive(writer: DatasetWriter, ep: CachedEpisode, cols: dict, task: str, fps: int) -> None:
    """Each span of one processed archive as a LeRobot episode."""
    for span in span_frames(ep):
        if len(span.images) >= LONGEST_S * fps:
            _say(f"warning: {cols['uvta/archive']} span {span.span} lasts over {LONGEST_S} s: "
                 "LeRobot's float32 timestamps miss its later frames")  # fmt: skip
        extra = {**cols, "uvta/span": span.span}
        writer.add(LeRobotEpisode(task, span.values, {VIDEO_KEY: span.images}, extra))


def export(args: argparse.Namespace) -> int:
    """Run one `uvta-export lerobot`; raises ExportError / DatasetError for the user."""
    replace = _check_out(args)
    if args.image_size % 2 or not 16 <= args.image_size <= MAX_IMAGE_PX:
        raise ExportError(f"--image-size {args.image_size}: use an even size from 16 to "
                          f"{MAX_IMAGE_PX} (the trainer's is 224)")  # fmt: skip
    if args.fps > 1000:
        raise ExportError(f"--fps {args.fps}: use at most 1000 frames per second (30)")
    vtpm = VtpmConfig.load()
    cache = EpisodeCache(args.cache, FrameConfig(rate_hz=args.fps), args.image_size)
    settings = {"writer": "uvta-export", "software_version": software_version(),
                "fps": args.fps, "image_size": args.image_size, "codec": pick_codec(),
                "processing": cache.settings_hash, "embodiment_ids": EMBODIMENT_ID}  # fmt: skip
    if output_state(args.out) == "ours" and not replace:
        old = json.loads((args.out / EXPORT_FILE).read_text())
        for key in ("fps", "image_size"):
            if old.get(key) != settings[key]:
                flag = "--" + key.replace("_", "-")
                raise ExportError(f"--out {args.out} was exported with {flag} {old.get(key)}, "
                                  f"not {settings[key]}; pass {flag} {old.get(key)}, or "
                                  "--force to rebuild it")  # fmt: skip
        if old.get("processing") != cache.settings_hash:
            raise ExportError(f"--out {args.out} was exported with other processing settings "
                              "(frame rate, image size, VTPM layout or cache format); "
                              "--force rebuilds it")  # fmt: skip
    found = load_episodes(args.archives, cache, args.task, args.strict, args.workers, _say)
    if found.other_task:
        _say(f"{found.other_task} episode(s) of other tasks than {args.task!r} not exported")
    wanted = (HUMAN, ROBOT) if args.embodiment == "both" else (args.embodiment,)
    episodes = [e for e in found.episodes if e.embodiment in wanted]
    roots = [a.resolve() for a in args.archives]
    try:
        columns = [_archive_columns(e, cache, roots) for e in episodes]
    except ArchiveError as e:
        raise ExportError(str(e)) from None
    degraded = [c for c in columns if c["uvta/degraded"]]
    for c in degraded:
        problems = [p for p in c["uvta/problems"].split(" | ") if p]
        why = problems[0] if problems else "no reason recorded"
        if len(problems) > 1:
            why += f"; {len(problems) - 1} more in uvta/problems"
        if args.strict:
            raise ExportError(f"{c['uvta/archive']} is degraded ({why}) (--strict)")
        _say(f"warning: {c['uvta/archive']} is degraded ({why}); exported with uvta/degraded")
    writer = DatasetWriter(
        args.out,
        args.fps,
        numeric_features(vtpm),
        {VIDEO_KEY: (args.image_size, args.image_size)},
        settings,
        ROBOT_TYPE,
        replace=replace,
    )
    have = set(writer.column(HASH))
    todo = [(e, c) for e, c in zip(episodes, columns, strict=True) if c[HASH] not in have]
    if not todo:
        if writer.episodes == 0:
            which = "" if args.embodiment == "both" else f"{args.embodiment} "
            where = " ".join(map(str, args.archives))
            raise ExportError(f"no usable {which}episodes of task {args.task!r} under "
                              f"{where}; see the warnings above")  # fmt: skip
        print(f"nothing new: {args.out} holds all {len(episodes)} usable archive(s) "
              f"({writer.episodes} episodes, {writer.frames} frames)")  # fmt: skip
        return 0
    if len(todo) < len(episodes):
        _say(f"{len(episodes) - len(todo)} archive(s) already in {args.out}; adding {len(todo)}")
    frames0, episodes0 = writer.frames, writer.episodes
    t0 = time.monotonic()
    try:
        for n, (ep, cols) in enumerate(todo, 1):
            _add_archive(writer, ep, cols, args.prompt or args.task, args.fps)
            if n == len(todo) or n % max(1, len(todo) // 20) == 0:
                rate = n / max(time.monotonic() - t0, 1e-9)
                _say(f"  exported {n}/{len(todo)} archives ({writer.frames - frames0} frames, "
                     f"{rate:.1f}/s, ETA {(len(todo) - n) / rate:.0f} s)")  # fmt: skip
        writer.finish()
    except BaseException:
        writer.abort()
        raise
    print(f"exported {writer.episodes - episodes0} episodes ({writer.frames - frames0} frames) "
          f"from {len(todo)} archive(s) to {args.out}: now {writer.episodes} episodes, "
          f"{writer.frames} frames; video {writer.codec}; rejected {len(found.rejected)}, "
          f"degraded {len(degraded)}")  # fmt: skip
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of uvta-export."""
    args = build_parser().parse_args(argv)
    try:
        return export(args)
    except (ExportError, DatasetError) as e:
        print(f"uvta-export: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"uvta-export: interrupted; {args.out} is as it was", file=sys.stderr)
        return 130
    except OSError as e:
        print(f"uvta-export: {e.filename or args.out}: {e.strerror}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
