"""`uvta-review`: archived episodes in the Rerun viewer, as .rrd recordings, or as a table.

Episodes are read through `uvta.archive.reader` and logged by the same `RerunLogger` as the live
view, with the same blueprint, on the episode's capture-time timeline.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

import rerun as rr

from uvta import outputs
from uvta.archive.reader import ArchiveError, Episode, open_episode
from uvta.archive.writer import MAGIC
from uvta.capture.episode_table import print_summary
from uvta.capture.rerun_log import REVIEW_RATES, Rates, RerunLogger, blueprint, other_cameras
from uvta.capture.viewer import (
    LOOPBACK,
    ViewerError,
    ViewerServer,
    check_viewer_url,
    connect_viewer,
    has_display,
    new_recording,
    spawn_viewer,
    viewer_reachable,
)


class UsageError(Exception):
    """A problem with the command line; printed as one line."""


def build_parser() -> argparse.ArgumentParser:
    """The command line of uvta-review."""
    p = argparse.ArgumentParser(
        prog="uvta-review",
        description="Open archived episodes in the Rerun viewer (same layout as the live "
        "view, on the capture-time timeline), save them as .rrd recordings, list an "
        "archive folder, or write its QA pages (offline HTML).",
    )
    p.add_argument(
        "episodes", nargs="*", type=Path, help="episode .mcap files (with --report: a folder)"
    )
    p.add_argument(
        "--summary", type=Path, metavar="DIR", help="print a table of the episodes under DIR"
    )
    out = p.add_mutually_exclusive_group()
    out.add_argument(
        "--save",
        type=Path,
        metavar="OUT",
        help="write a .rrd recording instead of viewing (one episode: the file; several: a "
        "folder, one <episode>.rrd each)",
    )
    out.add_argument(
        "--web", action="store_true", help="serve a web viewer on 127.0.0.1 until Ctrl-C"
    )
    p.add_argument(
        "--port",
        type=int,
        metavar="N",
        help="with --web: the web viewer's port (default 9090, or a free one if taken); its "
        "gRPC server takes 9876 or a free one",
    )
    p.add_argument(
        "--bind",
        default=LOOPBACK,
        metavar="ADDR",
        help=f"with --web: the address to listen on ({LOOPBACK}); any other is reachable by "
        "others and the viewer has no authentication (prefer SSH port forwarding)",
    )
    out.add_argument("--url", help="stream to a running viewer, e.g. rerun+http://HOST:9876/proxy")
    out.add_argument(
        "--report",
        type=Path,
        metavar="OUT",
        help="write a static HTML QA site of the episodes under the folder named (OUT/index.html "
        "and one page each); pages already in OUT are kept unless --force",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="let --save replace an existing file that is not an .rrd recording (never an "
        "episode being reviewed); let --report rewrite pages it wrote before",
    )
    return p


def log_episode(ep: Episode, rec: rr.RecordingStream, rates: Rates = REVIEW_RATES) -> int:
    """Log every message of `ep` to `rec` at its capture time; returns the messages read."""
    logger = RerunLogger(rec, rates)
    logger.log_static()
    logger.log_episode_info(ep.metadata)
    n = 0
    for m in ep.messages():
        logger.log(m.topic, m.message, m.publish_time_ns)
        n += 1
    logger.flush()
    return n


def _recording(ep: Episode) -> rr.RecordingStream:
    s = ep.session
    episode_id = s.get("episode_id") or ep.path.stem
    return new_recording(episode_id, f"{s.get('task', '?')} {episode_id}")


def _save_paths(episodes: list[Episode], target: Path, force: bool) -> list[Path]:
    """Where --save writes each episode, after refusing anything that would destroy data."""
    if len(episodes) > 1:
        if target.exists() and not target.is_dir():
            raise UsageError(f"--save {target}: is a file; name a folder for several episodes")
        paths = [target / f"{ep.path.stem}.rrd" for ep in episodes]
    else:
        if target.is_dir():
            raise UsageError(f"--save {target}: is a folder; name the .rrd file to write")
        paths = [target]
    inputs = {ep.path.resolve() for ep in episodes}
    for path in paths:
        if path.resolve() in inputs:
            raise UsageError(f"--save {path}: is an episode being reviewed; name another file")
        if path.suffix != ".rrd":
            raise UsageError(f"--save {path}: name a .rrd file to write, e.g. episode.rrd")
        if not path.is_file():
            continue
        with open(path, "rb") as f:
            is_mcap = f.read(len(MAGIC)) == MAGIC
        if is_mcap and not force:
            raise UsageError(f"--save {path}: is an MCAP episode; name another file or add --force")
    return paths


def _writable(folder: Path, flag: str) -> None:
    try:
        outputs.writable_folder(folder, flag)
    except outputs.OutputError as e:
        raise UsageError(str(e)) from None


def _save(episodes: list[Episode], target: Path, out: TextIO, force: bool = False) -> None:
    paths = _save_paths(episodes, target, force)
    _writable(paths[0].parent, f"--save {target}")
    for ep, path in zip(episodes, paths, strict=True):
        rec = _recording(ep)
        rec.save(path, default_blueprint=blueprint(live=False, cameras=other_cameras(ep.topics())))
        n = log_episode(ep, rec)
        rec.flush()
        rec.disconnect()
        print(f"{path}: {n} messages of {ep.path}", file=out)


def _stream(episodes: list[Episode], connect: Callable[[rr.RecordingStream], None]) -> None:
    for ep in episodes:
        rec = _recording(ep)
        connect(rec)
        log_episode(ep, rec)
        rec.flush()


def _until_interrupted() -> Callable[[], None]:
    """A wait for Ctrl-C or SIGTERM, armed now (before anyone is told to send one)."""
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())

    def wait() -> None:
        with contextlib.suppress(KeyboardInterrupt):
            stop.wait()

    return wait


def _view(args: argparse.Namespace, episodes: list[Episode], out: TextIO) -> None:
    bp = blueprint(
        live=False, cameras=sorted({c for ep in episodes for c in other_cameras(ep.topics())})
    )
    if args.url:
        if not viewer_reachable(check_viewer_url(args.url), timeout_s=2.0):
            raise UsageError(
                f"--url {args.url}: no viewer answers there; start one (`rerun`) or use --web"
            )
        _stream(episodes, lambda rec: connect_viewer(rec, args.url, bp))
        print(f"sent {len(episodes)} episode(s) to {args.url}", file=out)
    elif args.web:
        port = 9090 if args.port is None else args.port
        server = ViewerServer(web_port=port, bind=args.bind, exact_port=args.port is not None)
        try:
            _stream(episodes, lambda rec: connect_viewer(rec, server.grpc_url, bp))
            wait = _until_interrupted()
            if server.no_auth_line():
                print(f"uvta-review: {server.no_auth_line()}", file=sys.stderr)
            print(f"open {server.web_url}  (Ctrl-C to stop serving)", file=out, flush=True)
            wait()
        finally:
            server.close()
    elif has_display():
        first = [True]

        def connect(rec: rr.RecordingStream) -> None:
            if first[0]:
                spawn_viewer(rec, bp)  # one viewer; the other episodes join it
                first[0] = False
            else:
                connect_viewer(rec, "rerun+http://127.0.0.1:9876/proxy", bp)

        _stream(episodes, connect)
    else:
        raise UsageError("no display to open a viewer on: use --web (a browser) or --save FILE.rrd")


def _report(args: argparse.Namespace, out: TextIO) -> int:
    from uvta.capture.report import PageState, ReportError, write_report  # matplotlib: slow

    if len(args.episodes) != 1 or not args.episodes[0].exists():
        raise UsageError("--report OUT: name one archive folder (or episode file) to report on")
    try:
        res = write_report(args.episodes[0], args.report, args.force, lambda s: print(s, file=out))
    except ReportError as e:
        raise UsageError(str(e)) from None
    counts = ", ".join(f"{res.count(s)} {s.value}" for s in PageState if res.count(s))
    print(f"{res.index}: {len(res.states)} episode(s) ({counts or 'none found'})", file=out)
    return 0


def run(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    """Do what the arguments say; returns the exit code."""
    if args.summary is not None:
        if args.summary.is_file():
            raise UsageError(
                f"--summary {args.summary}: is a file; --summary lists the episodes under a "
                f"folder (to view this one: uvta-review {args.summary})"
            )
        if not args.summary.is_dir():
            raise UsageError(f"--summary {args.summary}: no such folder")
        print_summary(args.summary, out)
        return 0
    if not args.episodes:
        raise UsageError("name episode files (FILE.mcap ...) or --summary DIR")
    if args.report is not None:
        return _report(args, out)
    if not args.web and (args.port is not None or args.bind != LOOPBACK):
        raise UsageError("--port and --bind go with --web (the served web viewer)")
    if args.port is not None and not 0 < args.port < 65536:
        raise UsageError(f"--port {args.port}: give a TCP port, 1 to 65535")
    for p in args.episodes:
        if p.is_dir():
            raise UsageError(
                f"{p}: is a folder; name its episode files (FILE.mcap), list them with "
                f"--summary {p} or write their QA pages with {p} --report OUT"
            )
    episodes = [open_episode(p) for p in args.episodes]
    if args.save is not None:
        _save(episodes, args.save, out, force=args.force)
    else:
        _view(args, episodes, out)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of uvta-review."""
    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except (UsageError, ArchiveError, ViewerError) as e:
        print(f"uvta-review: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
