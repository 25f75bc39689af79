"""ipopt for failed Gauss-Newton frames in a worker process, so no frame waits for it.

CasADi holds the GIL through an ipopt solve (11-93 ms measured on bad frames, more than a
30 Hz frame), so a thread would stall the caller just the same: the fallback runs in its own
process instead (`uvta.ik.fallback_worker`, started as a fresh interpreter, so the caller's
main module is never imported again). The caller hands over a failed frame with `submit`
(when the worker is idle) and picks the answer up with `poll` on a later frame, which then
starts from it if it is the better posture. The worker builds the same problem from the
same URDF and config.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from uvta.ik.config import RetargetConfig


@dataclass(frozen=True)
class FallbackResult:
    """What ipopt made of one submitted frame."""

    q: np.ndarray  # (22,), within the frame's bounds
    objective: float  # 0.5 |r|^2, mm^2, for the frame's targets
    success: bool
    reason: str  # ipopt's return status


class BackgroundFallback:
    """One worker process running ipopt on one frame at a time.

    The process starts on the first `submit` (or `start`), from a short-lived thread, so
    neither a stream without failures nor the failing frame pays for it; a frame that
    fails while it is starting is not handed over.
    """

    def __init__(self, urdf: Path, config: RetargetConfig) -> None:
        self._setup = (str(urdf), config)
        self._send: Connection | None = None
        self._recv: Connection | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._starter: threading.Thread | None = None
        self.busy = False

    def start(self, wait: bool = False) -> None:
        """Start the worker (once); with `wait`, return when it has been started."""
        if self._starter is None:
            self._starter = threading.Thread(target=self._spawn, name="ik-fallback", daemon=True)
            self._starter.start()
        if wait:
            self._starter.join()

    def _spawn(self) -> None:
        jobs_r, jobs_w = os.pipe()
        results_r, results_w = os.pipe()
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "uvta.ik.fallback_worker", str(jobs_r), str(results_w)],
            pass_fds=(jobs_r, results_w),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,  # solver chatter must not reach the caller's output
        )
        os.close(jobs_r)
        os.close(results_w)
        send = Connection(jobs_w, readable=False)
        send.send(self._setup)
        self._recv = Connection(results_r, writable=False)
        self._send = send  # last: from here on `submit` uses it

    def submit(self, x0: np.ndarray, params: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> bool:
        """Hand a frame to the worker; False (nothing sent) while it starts or is busy."""
        self.start()
        if self.busy or self._send is None:
            return False
        try:
            self._send.send((x0.copy(), params.copy(), lb.copy(), ub.copy()))
        except OSError:  # the worker died: no more fallbacks, the frames go on without
            return False
        self.busy = True
        return True

    def poll(self) -> FallbackResult | None:
        """The finished answer, if there is one; never waits."""
        if not self.busy or self._recv is None or not self._recv.poll():
            return None
        self.busy = False
        try:
            q, f, success, reason = self._recv.recv()
        except (EOFError, OSError):
            return None
        return FallbackResult(np.asarray(q), float(f), bool(success), str(reason))

    def wait(self, timeout: float) -> bool:
        """Whether an answer is ready within `timeout` seconds (it stays for `poll`)."""
        return self.busy and self._recv is not None and self._recv.poll(timeout)

    def close(self) -> None:
        """Stop the worker."""
        if self._starter is not None:
            self._starter.join()
        if self._send is not None:
            with contextlib.suppress(OSError):  # the worker is gone already
                self._send.send(None)
            self._send.close()
        if self._proc is not None:
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        if self._recv is not None:
            self._recv.close()
        self._send = self._recv = self._proc = None
