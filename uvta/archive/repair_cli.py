"""`uvta-repair`: rebuild the summary and index of episodes whose recorder was killed, or
whose file has a damaged chunk (every intact chunk around it is kept)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from uvta.archive.layout import find_unfinished
from uvta.archive.repair import RepairError, find_damage, repair_episode
from uvta.archive.writer import is_being_written, is_finished


def _targets(paths: list[Path]) -> list[Path]:
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            out.extend(find_unfinished(p))
        elif p.is_file():
            out.append(p)
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
    return out


def main(argv: list[str] | None = None) -> int:
    """Entry point: repair each unfinished episode named or found under a folder."""
    p = argparse.ArgumentParser(
        prog="uvta-repair",
        description="Repair MCAP episodes left unfinished by a killed recorder, or with a "
        "damaged chunk: keeps every intact chunk and rebuilds the summary and index. The "
        "original is kept beside the repaired file as <name>.mcap.unfinished unless "
        "--no-backup. A file that is not MCAP is refused and left as it is (exit code 1).",
    )
    p.add_argument("paths", nargs="+", type=Path, help="episode files or archive folders")
    p.add_argument("--no-backup", action="store_true", help="do not keep the original file")
    args = p.parse_args(argv)
    try:
        targets = _targets(args.paths)
    except FileNotFoundError as e:
        print(f"uvta-repair: {e}", file=sys.stderr)
        return 2
    failed = 0
    for path in targets:
        if is_being_written(path):
            print(f"{path}: being recorded right now; left alone")
            continue
        try:
            damage = find_damage(path) if is_finished(path) else None
            if damage is not None and not damage.damaged_chunks:
                print(f"{path}: already complete; nothing to do")
                continue
            r = repair_episode(path, backup=not args.no_backup)
        except RepairError as e:
            print(f"uvta-repair: {e}", file=sys.stderr)
            failed += 1
            continue
        except OSError as e:
            print(f"uvta-repair: {path}: repair failed ({e.strerror or e}); the file is left "
                  "as it was", file=sys.stderr)  # fmt: skip
            failed += 1
            continue
        damaged = (
            f", {r.damaged_chunks} damaged chunk(s) ({r.damaged_bytes} bytes) skipped"
            if r.damaged_chunks
            else ""
        )
        print(
            f"{path}: repaired, {r.messages} messages on {r.channels} channels kept, "
            f"{r.lost_tail_bytes} bytes of torn tail dropped{damaged}"
        )
    if not targets:
        print("no unfinished episodes found")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
