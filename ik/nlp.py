"""The same IK problem as a CasADi `nlpsol`: ipopt (the fallback) and sqpmethod (comparisons)."""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from uvta.ik.config import SolverSettings
from uvta.ik.problem import Problem


@dataclass(frozen=True)
class Nlp:
    """An nlpsol over (q; p) with the problem's diagnostics beside it."""

    solver: ca.Function
    diagnostics: ca.Function  # (q, p) -> the unweighted errors, as Problem.diagnostics


def build_nlp(problem: Problem, name: str, settings: SolverSettings) -> Nlp:
    """ipopt (exact Hessian, bounded wall time) or sqpmethod (Gauss-Newton Hessian, qrqp)."""
    pr = problem
    nlp = {"x": pr.q, "p": pr.p, "f": pr.objective}
    if name == "ipopt":
        opts = {
            "print_time": False,
            "ipopt": {
                "print_level": 0,
                "sb": "yes",
                "max_iter": 200,
                "max_wall_time": 0.2,  # bounded time per frame, even on a bad frame
            },
        }
    elif name == "sqpmethod":  # measured: sqpmethod wants the full symmetric J'J
        jac = ca.jacobian(pr.residual, pr.q)
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", 0)
        gn = ca.Function("gn_hess_lag", [pr.q, pr.p, lam_f, lam_g], [lam_f * (jac.T @ jac)])
        quiet = {"print_iter": False, "print_header": False, "print_info": False}
        opts = {
            "qpsol": "qrqp",
            "hess_lag": gn,
            "qpsol_options": {**quiet, "error_on_fail": False},
            "print_header": False,
            "print_iteration": False,
            "print_status": False,
            "print_time": False,
            "max_iter": settings.max_iter,
            "tol_du": settings.tol,
            "min_step_size": settings.min_step,
            "calc_lam_p": False,
            "error_on_fail": False,
        }
    else:
        raise ValueError(f"no nlpsol set up for {name!r}; use 'ipopt' or 'sqpmethod'")
    return Nlp(
        ca.nlpsol(f"ik_{name}", name, nlp, opts),
        ca.Function("ik_diagnostics", [pr.q, pr.p], [pr.diagnostics]),
    )
