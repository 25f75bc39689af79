"""ipopt for failed Gauss-Newton frames in a worker process, so no frame waits for it.

CasADi holds the GIL through an ipopt solve (11-93 ms measured on bad frames, more than a
30 Hz frame), so a thread would stall the caller just the same: the fallback runs in its own
process instead. The caller hands over a failed frame with `submit` (when the worker is idle)
and picks the answer up with `poll` on a later frame, which then starts from it if it is the
better posture. The worker builds the same problem from the same URDF and config.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import threading
from dataclasses import dataclass
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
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
        self._args = (str(urdf), config)
        self._conn: Connection | None = None
        self._proc: BaseProcess | None = None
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
        ctx = mp.get_context("spawn")  # no fork of a process that runs threads
        conn, child = ctx.Pipe()
        proc = ctx.Process(target=_worker, args=(child, *self._args), daemon=True)
        proc.start()
        child.close()
        self._proc = proc
        self._conn = conn  # last: from here on `submit` uses it

    def submit(self, x0: np.ndarray, params: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> bool:
        """Hand a frame to the worker; False (nothing sent) while it starts or is busy."""
        self.start()
        if self.busy or self._conn is None:
            return False
        self._conn.send((x0.copy(), params.copy(), lb.copy(), ub.copy()))
        self.busy = True
        return True

    def poll(self) -> FallbackResult | None:
        """The finished answer, if there is one; never waits."""
        if not self.busy or self._conn is None or not self._conn.poll():
            return None
        self.busy = False
        q, f, success, reason = self._conn.recv()
        return FallbackResult(np.asarray(q), float(f), bool(success), str(reason))

    def wait(self, timeout: float) -> bool:
        """Whether an answer is ready within `timeout` seconds (it stays for `poll`)."""
        return self.busy and self._conn is not None and self._conn.poll(timeout)

    def close(self) -> None:
        """Stop the worker."""
        if self._starter is not None:
            self._starter.join()
        if self._conn is None or self._proc is None:
            return
        with contextlib.suppress(OSError):  # the worker is gone already
            self._conn.send(None)
        self._proc.join(timeout=5)
        if self._proc.is_alive():
            self._proc.terminate()
        self._conn.close()
        self._conn = None


def _worker(conn: Connection, urdf: str, config: RetargetConfig) -> None:
    with contextlib.suppress(OSError):
        os.nice(10)  # a rescue, not the main work: the capture threads come first
    from uvta.ik.hand import load_hand
    from uvta.ik.nlp import build_nlp
    from uvta.ik.problem import build_problem

    nlp = build_nlp(build_problem(load_hand(urdf), config), "ipopt", config.solver)
    while True:
        try:
            job = conn.recv()
        except EOFError:
            return
        if job is None:
            return
        x0, params, lb, ub = job
        sol = nlp.solver(x0=x0, p=params, lbx=lb, ubx=ub)
        stats = nlp.solver.stats()
        q = np.clip(np.asarray(sol["x"]).ravel(), lb, ub)
        conn.send(
            (q, float(sol["f"]), bool(stats.get("success", False)), stats.get("return_status", ""))
        )
