"""Box-constrained Gauss-Newton with a trust region, one compiled CasADi step per iteration.

Each step minimises the Gauss-Newton model 0.5 |r + J dq|^2 (Hessian J'J, full and
symmetric) subject to the joint limits and a box trust region |dq| <= delta: a small convex
QP that CasADi's `daqp` (or `qrqp`) solves inside the same generated function. The loop
around it (accept or reject, grow or shrink delta, stop) is a few lines of Python, so every
solve reports its iterations and why it stopped; CasADi's generated `sqpmethod` keeps both
to itself, and its Python call costs more than the solve. daqp because qrqp at times stops
with a bound broken by a lot (the step is clipped back into the box either way).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from uvta.ik.compiled import (
    BufferedFunction,
    casadi_library_flags,
    compile_function,
    compiler_available,
)
from uvta.ik.problem import Problem

REGULARISATION = 1e-6  # mm^2/rad^2 on the Hessian diagonal, so a straight finger stays solvable


def step_function(problem: Problem, qpsol: str = "qrqp") -> ca.Function:
    """(q, p, lb, ub, delta) -> (dq, f, projected gradient inf-norm, predicted decrease, diag)."""
    q, p = problem.q, problem.p
    n = q.shape[0]
    r = problem.residual
    jac = ca.jacobian(r, q)
    hess = jac.T @ jac + REGULARISATION * ca.SX.eye(n)
    grad = jac.T @ r
    lb, ub = ca.SX.sym("lb", n), ca.SX.sym("ub", n)
    # A gradient component pushing against an active bound is not a reason to go on.
    free = ca.logic_not(
        ca.logic_or(
            ca.logic_and(q <= lb + 1e-12, grad > 0), ca.logic_and(q >= ub - 1e-12, grad < 0)
        )
    )
    pgrad = ca.mmax(ca.fabs(free * grad))
    model = ca.Function(
        "ik_model",
        [q, p, lb, ub],
        [hess, grad, 0.5 * ca.sumsqr(r), pgrad, problem.diagnostics],
    )
    quiet = {"print_iter": False, "print_header": False, "print_info": False}
    qp = ca.conic(
        "ik_qp",
        qpsol,
        {"h": hess.sparsity(), "a": ca.Sparsity(0, n)},
        {**(quiet if qpsol == "qrqp" else {}), "error_on_fail": False},
    )
    mq, mp = ca.MX.sym("q", n), ca.MX.sym("p", p.shape[0])
    mlb, mub, delta = ca.MX.sym("lb", n), ca.MX.sym("ub", n), ca.MX.sym("delta")
    h, g, f, pg, diag = model(mq, mp, mlb, mub)
    lbx, ubx = ca.fmax(mlb - mq, -delta), ca.fmin(mub - mq, delta)
    # Clip: an active-set QP that stops early may leave a bound slightly (or not so) broken.
    dq = ca.fmin(ca.fmax(qp(h=h, g=g, lbx=lbx, ubx=ubx)["x"], lbx), ubx)
    pred = -(ca.dot(g, dq) + 0.5 * ca.bilin(h, dq, dq))
    return ca.Function(
        "ik_step",
        [mq, mp, mlb, mub, delta],
        [dq, f, pg, pred, diag],
        ["q", "p", "lb", "ub", "delta"],
        ["dq", "f", "pgrad", "pred", "diag"],
    )


def build_step(
    problem: Problem, qpsol: str, compile: bool, cache_dir: Path | None
) -> tuple[BufferedFunction, str]:
    """The step as compiled C if possible (qpsol, else qrqp), else interpreted; and its QP."""
    choices = [qpsol] if qpsol == "qrqp" else [qpsol, "qrqp"]
    if compile and compiler_available():
        for name in choices:
            try:
                extra = casadi_library_flags(name) if name != "qrqp" else ()
            except FileNotFoundError:
                continue
            step = compile_function(step_function(problem, name), cache_dir, extra=extra)
            if step is not None:
                return step, name
    name = qpsol if ca.has_conic(qpsol) else "qrqp"
    return BufferedFunction(step_function(problem, name)), name


@dataclass(frozen=True)
class Stopping:
    """When the trust-region loop ends."""

    max_iter: int = 25
    tol: float = 1e-4  # projected gradient inf-norm (mm^2 per rad)
    # A full (not trust-region-bound) step that promises less than ftol_abs + ftol_rel * f
    # is not worth taking: at f = 0.3 mm^2 the bound leaves < 0.03 mm of fingertip error.
    ftol_abs: float = 1e-6  # mm^2
    ftol_rel: float = 1e-3
    # An accepted step that gained less than ftol_abs + ftol_stall * f ends the solve: far
    # out of reach (f ~ 600 mm^2) Gauss-Newton creeps, and the last 0.1 % is not worth it.
    ftol_stall: float = 1e-4
    min_step: float = 1e-9  # rad
    delta0: float = 1.0  # rad, first trust-region radius
    delta_max: float = 2.0


@dataclass
class Outcome:
    """What one run of the loop did; `step.outputs` hold the values at the returned point."""

    q: np.ndarray
    iterations: int
    evaluations: int
    converged: bool
    reason: str


def solve(step: BufferedFunction, q0: np.ndarray, stop: Stopping) -> Outcome:
    """Run the loop from q0 (within bounds); `step.inputs[1]` must hold the parameters."""
    q_in, _, _, _, delta_in = step.inputs
    dq_out, f_out, pg_out, pred_out, _ = step.outputs
    q = q0.copy()
    delta = stop.delta0
    q_in[:] = q
    delta_in[0] = delta
    step()
    evaluations = 1
    f, pred = f_out[0], pred_out[0]
    iterations = 0
    while True:
        if not np.isfinite(f):
            return Outcome(q, iterations, evaluations, False, "not finite")
        if pg_out[0] <= stop.tol:
            return Outcome(q, iterations, evaluations, True, "converged")
        size = float(np.max(np.abs(dq_out)))
        if size <= stop.min_step:
            return Outcome(q, iterations, evaluations, True, "small step")
        if size < 0.99 * delta and pred <= stop.ftol_abs + stop.ftol_rel * f:
            return Outcome(q, iterations, evaluations, True, "converged")
        if iterations >= stop.max_iter:
            return Outcome(q, iterations, evaluations, False, "max_iter")
        iterations += 1
        q_try = q + dq_out
        q_in[:] = q_try
        step()
        evaluations += 1
        f_try = f_out[0]
        rho = (f - f_try) / pred if pred > 0 else -1.0
        if f_try < f and rho > 1e-4:
            gain = f - f_try
            q, f, pred = q_try, f_try, pred_out[0]
            if gain <= stop.ftol_abs + stop.ftol_stall * f:
                return Outcome(q, iterations, evaluations, True, "stalled")
            if rho > 0.75 and size >= 0.99 * delta:
                delta = min(2.0 * delta, stop.delta_max)
            elif rho < 0.25:
                delta = max(0.25 * size, stop.min_step)
        else:  # the model promised too much: retry from q with a smaller region
            delta = 0.25 * size
            if delta <= stop.min_step:
                q_in[:] = q
                step()
                return Outcome(q, iterations, evaluations + 1, True, "small step")
            q_in[:] = q
            delta_in[0] = delta
            step()
            evaluations += 1
            f, pred = f_out[0], pred_out[0]
        delta_in[0] = delta
