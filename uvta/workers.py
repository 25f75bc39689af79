"""Worker processes that leave Ctrl-C to their parent and die with it.

`ProcessPoolExecutor(initializer=child_of_parent)`: a worker ignores SIGINT (the parent
stops the pool and prints one line, instead of every worker printing a traceback) and, on
Linux, is killed when its parent dies, so no orphan goes on working. `pool_size` bounds a
pool by the work there is and the CPUs there are.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

_PR_SET_PDEATHSIG = 1


def child_of_parent() -> None:
    """Pool initializer: ignore SIGINT, and get SIGKILL when the parent process dies."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass  # no prctl: the pool's own shutdown still stops the workers
        if os.getppid() == 1:  # the parent died before prctl took effect
            os._exit(1)


def loader_worker(worker_id: int) -> None:
    """DataLoader `worker_init_fn`: as `child_of_parent`, for torch's loader workers."""
    child_of_parent()


def pool_size(asked: int | None, jobs: int) -> int:
    """Workers for `jobs` pieces of work: as asked, at most one per job and one per CPU."""
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(asked or cpus or 1, jobs, cpus or 1))
