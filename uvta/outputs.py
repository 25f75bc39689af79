"""The output rule every writing flag follows, in one place.

- An existing file is replaced only with `--force` (REPLACE_FLAG); `--force` means that and
  nothing else in every command.
- An MCAP episode, a folder, and an input of the same command are never replaced, `--force`
  or not.
- Every write goes to a temporary file beside the target, renamed into place once complete:
  an interrupted or failed write leaves the old file (or none) and no partial one.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

REPLACE_FLAG = "--force"
MCAP_MAGIC = b"\x89MCAP0\r\n"


class OutputError(ValueError):
    """An output that would destroy data or cannot be written; the message is one line."""


def is_episode(path: Path) -> bool:
    """Whether `path` is a file starting with the MCAP magic bytes (whatever its name)."""
    try:
        with open(path, "rb") as f:
            return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


def holds_episodes(folder: Path, limit: int = 10000) -> bool:
    """Whether a folder holds an MCAP episode anywhere below it (looks at `limit` files)."""
    for i, p in enumerate(Path(folder).rglob("*")):
        if i >= limit:
            return True  # too large to tell: treat as precious
        if p.is_file() and (p.suffix == ".mcap" or is_episode(p)):
            return True
    return False


def writable_folder(folder: Path, what: str) -> None:
    """Create `folder` if needed and check that a file can be written in it."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        raise OutputError(
            f"{what}: cannot write in {folder} ({e.strerror or e}); choose a writable folder"
        ) from None


def check_output(path: Path, flag: str, force: bool = False, inputs: Iterable[Path] = ()) -> Path:
    """Refuse an output file that would destroy data (one-line OutputError); returns it.

    `flag` names the option in messages (e.g. "--out"); `inputs` are the command's inputs,
    never written whatever `force` says. The folder is created and checked for writing.
    """
    path = Path(path)
    what = f"{flag} {path}"
    if path.is_dir():
        raise OutputError(f"{what}: is a folder; name the file to write")
    resolved = path.resolve()
    if any(Path(i).resolve() == resolved for i in inputs):
        raise OutputError(f"{what}: is an input of this command; name another file")
    if path.exists():
        if is_episode(path):
            raise OutputError(
                f"{what}: is an MCAP episode; name another file ({REPLACE_FLAG} never "
                "replaces an episode)"
            )
        if not force:
            raise OutputError(
                f"{what}: exists; pass {REPLACE_FLAG} to replace it, or name another file"
            )
    writable_folder(path.parent, what)
    return path


def check_output_folder(
    folder: Path, flag: str, force: bool = False, can_force: bool = True
) -> Path:
    """Refuse an output folder that is a file, or that holds files and no `force`.

    A folder holding MCAP episodes is refused even with `force`; `can_force` says whether
    the command has the flag, so that the message offers it only then.
    """
    folder = Path(folder)
    what = f"{flag} {folder}"
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{what}: is a file; name a folder")
    if folder.is_dir() and any(folder.iterdir()):
        if holds_episodes(folder):
            raise OutputError(f"{what}: holds MCAP episodes; name another folder")
        if not force:
            offer = f" or pass {REPLACE_FLAG}" if can_force else ""
            raise OutputError(f"{what}: is not empty; name a new or empty folder{offer}")
    writable_folder(folder, what)
    return folder


def write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file renamed into place (fsynced)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError):
            raise OutputError(f"{path}: cannot write ({e.strerror or e})") from None
        raise


def write_text(path: Path, text: str) -> None:
    """Write UTF-8 `text` to `path` through a temporary file renamed into place."""
    write_bytes(path, text.encode("utf-8"))
