"""The background fallback's process: ipopt on the frames `uvta.ik.fallback` sends.

Run as `python -m uvta.ik.fallback_worker JOBS_FD RESULTS_FD`: the first message on JOBS is
(urdf, config), then one (x0, params, lb, ub) per frame, answered on RESULTS with
(q, objective, success, ipopt status); None or a closed pipe ends it.
"""

from __future__ import annotations

import contextlib
import os
import sys
from multiprocessing.connection import Connection

import numpy as np


def serve(jobs: Connection, results: Connection) -> None:
    """Answer frames until told to stop."""
    from uvta.ik.hand import load_hand
    from uvta.ik.nlp import build_nlp
    from uvta.ik.problem import build_problem

    urdf, config = jobs.recv()
    nlp = build_nlp(build_problem(load_hand(urdf), config), "ipopt", config.solver)
    while True:
        try:
            job = jobs.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        x0, params, lb, ub = job
        sol = nlp.solver(x0=x0, p=params, lbx=lb, ubx=ub)
        stats = nlp.solver.stats()
        q = np.clip(np.asarray(sol["x"]).ravel(), lb, ub)
        status = str(stats.get("return_status", ""))
        results.send((q, float(sol["f"]), bool(stats.get("success", False)), status))


if __name__ == "__main__":
    with contextlib.suppress(OSError):
        os.nice(10)  # a rescue, not the main work: the capture threads come first
    serve(
        Connection(int(sys.argv[1]), writable=False), Connection(int(sys.argv[2]), readable=False)
    )
