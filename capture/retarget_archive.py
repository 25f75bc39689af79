"""`uvta-retarget`: recompute the derived hand channels of archived episodes.

Every `/exo/encoders` sample is run through the exoskeleton FK and the Sharpa IK again
(fingertip poses, as online; for example after a new exo model or calibration), and
`/hand/fingertips` and `/hand/sharpa/joints` are replaced; every other message, the metadata
and the attachments are copied unchanged. Episodes run in parallel processes; within one the
IK warm-starts from frame to frame. Each file is rewritten next to itself and replaces the
original only once complete and fsynced, so an interrupted run leaves every episode whole.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from uvta.archive.layout import find_episodes
from uvta.archive.reader import ArchiveError, open_episode
from uvta.archive.schema import PosesInFrame, SharpaJoints
from uvta.archive.topics import DERIVED_METADATA, EXO, FINGERTIPS, SHARPA_JOINTS
from uvta.archive.writer import EpisodeWriter
from uvta.capture.retarget import messages
from uvta.ik.exo_retarget import ExoRetargeter
from uvta.version import software_version
from uvta.workers import child_of_parent, pool_size


class NotRetargeted(ArchiveError):
    """An episode with nothing to retarget (a robot episode: no exoskeleton); left as it is."""


def retarget_episode(path: Path, exo_model: str | None = None, urdf: str | None = None) -> int:
    """Rewrite one episode with freshly retargeted hand channels; returns frames solved.

    A robot episode (no exoskeleton, its joints are the robot's own) raises NotRetargeted
    and is not touched.
    """
    from uvta.ik import SharpaIK, load_exo

    path = Path(path)
    ep = open_episode(path)
    if ep.session.get("embodiment") == "robot" or EXO not in ep.topics():
        embodiment = ep.session.get("embodiment", "unknown")
        raise NotRetargeted(f"{path}: {embodiment} episode with no {EXO} to retarget; left as is")
    exo, ik = load_exo(exo_model), SharpaIK(urdf=urdf)
    tmp = path.with_name(path.name + ".retargeting")
    tmp.unlink(missing_ok=True)
    w = EpisodeWriter(tmp)
    solved = 0
    solve = ExoRetargeter(exo, ik)
    try:
        for name, data in ep.metadata.items():
            w.add_metadata(name, data)
        w.add_metadata(
            "uvta.retarget",
            {
                "software_version": software_version(),
                "exo_model": exo_model or "default",
                "urdf": urdf or "default",
                "at_ns": str(time.time_ns()),
            },
        )
        for a in ep.attachments():
            w.add_attachment(a.name, a.data, a.media_type, a.log_time_ns)
        w.channel(FINGERTIPS, PosesInFrame, DERIVED_METADATA)
        w.channel(SHARPA_JOINTS, SharpaJoints, DERIVED_METADATA)
        for m in ep.messages():
            if m.topic in (FINGERTIPS, SHARPA_JOINTS):
                continue  # the old derived values are replaced
            w.write(m.topic, m.message, m.log_time_ns, m.publish_time_ns)
            if m.topic == EXO:
                r = solve(list(m.message.angles), m.publish_time_ns, m.message.seq)
                for topic, msg in messages(r, ik.joint_names):
                    w.write(topic, msg, m.log_time_ns, m.publish_time_ns)
                solved += 1
        w.close()
    except BaseException:
        w.abandon()
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    return solved


def main(argv: list[str] | None = None) -> int:
    """Entry point: retarget every episode named or found under the given folders."""
    p = argparse.ArgumentParser(prog="uvta-retarget", description=__doc__.splitlines()[0])
    p.add_argument("paths", nargs="+", type=Path, help="episode files or archive folders")
    p.add_argument("--exo-model", help="exoskeleton description TOML (default: the built-in)")
    p.add_argument("--urdf", help="hand URDF to retarget to (default: ik/sharpa_wave.urdf)")
    p.add_argument(
        "--jobs",
        type=int,
        help="parallel processes, at most one per file and per CPU (default: one per CPU)",
    )
    args = p.parse_args(argv)
    if args.jobs is not None and args.jobs < 1:
        print(f"uvta-retarget: --jobs {args.jobs}: must be at least 1", file=sys.stderr)
        return 2
    try:  # the models, once here: a bad file is one line, not a traceback from every worker
        from uvta.ik import load_exo, load_hand

        load_exo(args.exo_model)
        load_hand(args.urdf)
    except ValueError as e:
        print(f"uvta-retarget: {e}", file=sys.stderr)
        return 2
    files: list[Path] = []
    for path in args.paths:
        if path.is_dir():
            files.extend(find_episodes(path))
        elif path.is_file():
            files.append(path)
        else:
            print(f"uvta-retarget: {path}: no such file or folder", file=sys.stderr)
            return 2
    if not files:
        print("uvta-retarget: no episodes found", file=sys.stderr)
        return 2
    for folder in sorted({f.resolve().parent for f in files}):
        if not os.access(folder, os.W_OK):
            print(f"uvta-retarget: {folder}: read-only folder; episodes are rewritten beside "
                  "themselves: make it writable, or copy them elsewhere",
                  file=sys.stderr)  # fmt: skip
            return 2
    pool = ProcessPoolExecutor(pool_size(args.jobs, len(files)), initializer=child_of_parent)
    try:
        failed = _run(pool, files, args.exo_model, args.urdf)
    except KeyboardInterrupt:
        workers = list((getattr(pool, "_processes", None) or {}).values())
        for proc in workers:
            proc.kill()  # an episode half-rewritten stays whole: its temporary file is dropped
        for proc in workers:
            proc.join(1.0)
        pool.shutdown(wait=True, cancel_futures=True)  # the pool sees its workers gone
        for f in files:
            tmp = f.with_name(f.name + ".retargeting")
            tmp.unlink(missing_ok=True)
        print("uvta-retarget: stopped (Ctrl-C); the episodes finished so far are retargeted, "
              "the others untouched", file=sys.stderr)  # fmt: skip
        return 130
    pool.shutdown()
    return 1 if failed else 0


def _run(pool: ProcessPoolExecutor, files: list[Path], exo_model: str | None,
         urdf: str | None) -> int:  # fmt: skip
    """Retarget `files` on `pool`, printing each as it completes; returns how many failed."""
    t0, frames, failed = time.monotonic(), 0, 0
    jobs = {pool.submit(retarget_episode, f, exo_model, urdf): f for f in files}
    for done, fut in enumerate(as_completed(jobs), 1):
        f = jobs[fut]
        try:
            n = fut.result()
        except NotRetargeted as e:
            print(f"[{done}/{len(files)}] {e}")
            continue
        except ArchiveError as e:
            failed += 1
            print(f"[{done}/{len(files)}] skipped: {e}", file=sys.stderr)
            continue
        frames += n
        rate = frames / max(time.monotonic() - t0, 1e-9)
        print(f"[{done}/{len(files)}] {f}: {n} frames ({rate:.0f} frames/s overall)", flush=True)
    return failed


if __name__ == "__main__":
    sys.exit(main())
