"""Ctrl-C that stops a command within a deadline, even inside a long native call.

A Python signal handler runs only when the main thread returns to Python code, which a long
torch operation may not do for seconds. Here the signal's wakeup fd (written by the C-level
handler at once) is watched by a thread: the main thread still gets its KeyboardInterrupt
(so the command unwinds and says what it kept), and should that not end the process within
`deadline_s`, the watcher prints the command's line and exits with 130.
Whatever was written through a temporary file renamed into place stays whole.
"""

from __future__ import annotations

import os
import select
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager


class _Said:
    """Whether the stop line was printed: by the unwinding command or by the watcher."""

    def __init__(self) -> None:
        self.lock, self.done = threading.Lock(), False

    def once(self, line: str) -> None:
        """Print `line` on stderr unless it was printed already."""
        with self.lock:
            if not self.done:
                self.done = True
                print(line, file=sys.stderr, flush=True)


@contextmanager
def stop_within(deadline_s: float, line: Callable[[], str]) -> Iterator[_Said]:
    """Within the block, Ctrl-C ends the process in `deadline_s` at most; yields the printer
    the block's own KeyboardInterrupt handler uses so that the line appears once."""
    said = _Said()
    if threading.current_thread() is not threading.main_thread():
        yield said
        return
    r, w = os.pipe()
    os.set_blocking(w, False)
    old_fd = signal.set_wakeup_fd(w)  # written by the C handler, whatever the main thread does
    quit_, interrupted = threading.Event(), threading.Event()

    def watch() -> None:
        while not quit_.is_set():
            if not select.select([r], [], [], 0.2)[0]:
                continue
            if signal.SIGINT not in os.read(r, 64):
                continue
            interrupted.set()  # the main thread gets its KeyboardInterrupt as usual
            threading.Event().wait(deadline_s)  # it unwinds, or the process ends here
            said.once(line())
            os._exit(130)

    watcher = threading.Thread(target=watch, name="ctrl-c", daemon=True)
    watcher.start()
    try:
        yield said
    finally:
        if not interrupted.is_set():  # else the watcher ends the process at the deadline
            quit_.set()
            watcher.join(1.0)
            signal.set_wakeup_fd(old_fd)
            os.close(r)
            os.close(w)
