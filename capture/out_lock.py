"""One capture per archive folder: an advisory lock on `<out>/.uvta-capture.lock`.

The lock is an flock on a file the first capture keeps open, so the kernel releases it when
that process ends, however it ends (a crash or a kill included); the file says who holds it,
so a second capture is refused naming the first. Without it, the second one would "repair"
the first one's episode in progress as if it were left over from a crash.
"""

from __future__ import annotations

import datetime as dt
import fcntl
import os
from pathlib import Path
from typing import IO

LOCK_NAME = ".uvta-capture.lock"


class OutLocked(Exception):
    """Another capture is recording into the same folder; the message names it."""


def lock_out(out: Path) -> IO[str]:
    """Hold the archive folder's lock for this process; keep the returned file open."""
    path = Path(out) / LOCK_NAME
    f = open(path, "a+", encoding="utf-8")  # noqa: SIM115 - held open for the process's life
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise OutLocked(
            f"--out {out}: {holder} is recording into it; wait for it to finish or choose "
            "another --out"
        ) from None
    f.seek(0)
    f.truncate()
    started = dt.datetime.now().isoformat(timespec="seconds")
    f.write(f"uvta-capture pid {os.getpid()} (started {started})\n")
    f.flush()
    return f
