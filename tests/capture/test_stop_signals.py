"""A signal stops `uvta-capture` even where a timed queue wait would not come back.

CPython's C `SimpleQueue.get(timeout)`, interrupted by a signal whose handling outlasts the
deadline, goes on waiting with no timeout at all (the first test shows it where the running
interpreter still does so). The capture's key wait must therefore be woken by an item.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

_LATE_SIGNAL = """
import os, queue, signal, threading, time
q = queue.SimpleQueue()
signal.signal(signal.SIGUSR1, lambda *_: time.sleep(0.3))  # handled past the deadline
threading.Timer(0.1, os.kill, (os.getpid(), signal.SIGUSR1)).start()
try:
    q.get(timeout=0.2)
except queue.Empty:
    print("timed out")
"""

_CAPTURE_WAIT = """
import os, queue, signal, sys, threading
from uvta.capture.cli import stop_on_signals
stop, keys = threading.Event(), queue.SimpleQueue()
stop_on_signals(stop, keys)
threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGNAME)).start()
key = keys.get()  # no timeout: the state the interrupted timed wait above is left in
print(repr(key), stop.is_set())
"""


def _run(code: str, timeout_s: float) -> subprocess.CompletedProcess[str] | None:
    try:
        return subprocess.run(
            [sys.executable, "-c", textwrap.dedent(code)],
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
    except subprocess.TimeoutExpired:
        return None


def test_the_interpreter_hazard_the_signal_watcher_is_for() -> None:
    done = _run(_LATE_SIGNAL, timeout_s=5.0)
    if done is not None:
        pytest.skip(f"this interpreter's SimpleQueue times out after a late signal: {done.stdout}")
    # still waiting 5 s into a 0.2 s wait: the hang that stop_on_signals works around


@pytest.mark.parametrize("name", ["SIGINT", "SIGTERM"])
def test_a_signal_sets_stop_and_wakes_the_key_wait(name: str) -> None:
    done = _run(_CAPTURE_WAIT.replace("SIGNAME", name), timeout_s=30.0)
    assert done is not None, f"{name} did not wake a wait on the key queue"
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "'\\x00' True"
