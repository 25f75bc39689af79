"""SharpaIK: fingertip targets in the palm frame -> the 22 Sharpa Wave joint angles.

Per frame: a box-constrained Gauss-Newton (one compiled CasADi step per iteration, its QP
solved by daqp or qrqp, see `uvta.ik.gauss_newton`) warm-started from the previous solution,
within the joint limits and the rate limit; when it fails, the same problem goes to ipopt and
the status says so. With `background_fallback` (online use) ipopt runs in a worker process
instead: the frame keeps the Gauss-Newton posture at once, and a later frame starts from
ipopt's answer if that is the better posture. Built once per (hand model, config). One
instance serves one thread: it keeps its buffers and its last solution.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import uvta.ik.gauss_newton as gauss_newton
from uvta.ik.config import RetargetConfig, load_config
from uvta.ik.fallback import BackgroundFallback
from uvta.ik.hand import HandModel, load_hand
from uvta.ik.nlp import Nlp, build_nlp
from uvta.ik.problem import Problem, build_problem, pack_params
from uvta.ik.symbolic import fk_function

METHODS = ("gn", "ipopt", "sqpmethod")
COLD_DT = 1.0  # s: how old the neutral posture counts as on a cold start


@dataclass(frozen=True, slots=True)
class SolveStatus:
    """How one solve went, and the errors left at its solution."""

    success: bool
    method: str  # the method that produced the answer: "gn", "ipopt" or "sqpmethod"
    fallback: bool  # the first method failed and ipopt was tried
    reason: str  # why it stopped ("converged", "small step", "max_iter", ipopt's status...)
    iterations: int
    objective: float  # 0.5 |r|^2, mm^2
    time_s: float
    tip_error: np.ndarray  # (5,) m, fingertip position error
    vector_error: np.ndarray  # (4,) m, thumb-to-finger vector error, index..little
    direction_error: np.ndarray  # (5,) rad, fingertip z axis to target's; 0 without poses
    coupling: np.ndarray  # (k,) rad, coupling residuals in config order
    out_of_reach: np.ndarray  # (5,) m, how far each target lies beyond its finger's reach

    def replace(self, **changes: object) -> SolveStatus:
        """A copy with some fields changed."""
        return dataclasses.replace(self, **changes)


@dataclass
class Counters:
    """Running totals over the solver's life."""

    solves: int = 0
    failures: int = 0  # the first method failed
    fallbacks_failed: int = 0  # ipopt failed too
    fallbacks_used: int = 0  # background answers a later frame started from
    iterations: int = 0


class SharpaIK:
    """Retarget fingertip positions or poses to the 22 Sharpa Wave joints.

    `urdf` swaps in another description with the Sharpa joint and link names (the vendor's);
    `config` another retargeting TOML; `compile=False` skips the C compiler; `method` picks
    "gn" (default), "ipopt" or "sqpmethod" (the last two for comparisons).
    """

    def __init__(
        self,
        urdf: str | Path | None = None,
        config: str | Path | RetargetConfig | None = None,
        *,
        method: str = "gn",
        compile: bool = True,
        cache_dir: str | Path | None = None,
    ) -> None:
        if method not in METHODS:
            raise ValueError(f"method {method!r} is not one of {', '.join(METHODS)}")
        self.model: HandModel = load_hand(urdf)
        self.config = config if isinstance(config, RetargetConfig) else load_config(config)
        self.problem: Problem = build_problem(self.model, self.config)
        self.method = method
        s = self.config.solver
        self._stop = gauss_newton.Stopping(
            max_iter=s.max_iter,
            tol=s.tol,
            ftol_abs=s.ftol_abs,
            ftol_rel=s.ftol_rel,
            ftol_stall=s.ftol_stall,
            min_step=s.min_step,
        )
        cache = Path(cache_dir) if cache_dir is not None else None
        self._step, self.qpsol = gauss_newton.build_step(self.problem, s.qpsol, compile, cache)
        self._fk = fk_function(self.model)
        self._nlps: dict[str, Nlp] = {}
        self.neutral = _neutral(self.model)
        self._last: np.ndarray | None = None
        self._background: BackgroundFallback | None = None
        self._generation = 0  # bumped by reset: background answers from before are stale
        self._submitted = 0
        self.status: SolveStatus | None = None
        self.counters = Counters()

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The 22 joint names in the Sharpa reference order."""
        return self.model.joint_names

    @property
    def compiled(self) -> bool:
        """Whether the per-frame step runs as compiled C."""
        return self._step.compiled

    @property
    def background_fallback(self) -> bool:
        """Whether failed frames go to ipopt in a worker process instead of waiting for it."""
        return self._background is not None

    @background_fallback.setter
    def background_fallback(self, on: bool) -> None:
        if on and self._background is None and self.config.solver.fallback:
            self._background = BackgroundFallback(self.model.path, self.config)
        elif not on and self._background is not None:
            self._background.close()
            self._background = None

    @property
    def background(self) -> BackgroundFallback | None:
        """The background fallback's worker, while `background_fallback` is on."""
        return self._background

    def close(self) -> None:
        """Stop the background fallback's worker, if any."""
        self.background_fallback = False

    def reset(self) -> None:
        """Forget the previous solution (the next solve starts from the neutral posture)."""
        self._last = None
        self._generation += 1

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Fingertip positions (5, 3), palm frame, metres, of the joint vector q (22,)."""
        return np.asarray(self._fk(np.asarray(q, dtype=np.float64))[0]).T.copy()

    def solve(
        self,
        tips: np.ndarray,
        q_prev: np.ndarray | None = None,
        dt: float | None = None,
        *,
        one_off: bool = False,
    ) -> np.ndarray:
        """Joint angles (22,) for fingertip targets (5, 3) positions or (5, 4, 4) poses.

        `q_prev` is the warm start and the reference of the temporal term; by default the
        previous solution of this solver. `dt` (s) is the time since that posture: it
        scales the temporal term and sets the rate limit (no joint faster than
        `speed_limit` times its velocity limit); by default one nominal frame period,
        `config.weights.frame_dt` (1 / frame_rate: 1/30 s unless the config says), so a
        stream solved frame by frame with `solve(tips, q_prev)` is smooth. `one_off=True`
        (without `dt`) says there is no history: `q_prev` is only the warm start and the
        temporal term's reference at one frame's weight, and no rate limit holds. After
        `reset`, with no `q_prev`, the solve starts cold from the neutral posture, with the
        temporal term of a posture one second old (it only picks among equally good
        answers) and no rate limit.
        """
        t0 = time.perf_counter()
        pos, dirs = _targets(tips)
        cold = False
        if dt is not None and not (np.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        if one_off and dt is not None:
            raise ValueError("one_off=True is a solve without a time step: give dt or one_off")
        if q_prev is not None:
            ref = _joints(q_prev)
        elif self._last is None:
            ref, dt, cold = self.neutral, COLD_DT, True
        else:
            ref = self._last
        if dt is None:
            dt = self.config.weights.frame_dt
        q0 = np.clip(ref, self.model.lower, self.model.upper)
        params = self._step.inputs[1]
        pack_params(pos, dirs, q0, self.config.weights.temporal(dt), out=params)
        self._bounds(q0, None if cold or one_off else dt)
        if self.method == "gn":
            q = self._solve_gn(self._start(q0), t0)
        else:
            q = self._solve_nlp(self.method, q0, params, False, t0)
        self._last = q
        self.counters.solves += 1
        self.counters.iterations += self.status.iterations
        return q.copy()

    def solve_sequence(
        self, tips: np.ndarray, q_prev: np.ndarray | None = None, dt: float | None = None
    ) -> np.ndarray:
        """Joint angles (N, 22) for a sequence of targets (N, 5, 3) or (N, 5, 4, 4), `dt`
        seconds apart (default: the nominal frame period; see `solve`)."""
        tips = np.asarray(tips, dtype=np.float64)
        if tips.ndim not in (3, 4):
            raise ValueError(f"tips must be (N, 5, 3) or (N, 5, 4, 4), got {tips.shape}")
        out = np.empty((len(tips), len(self.joint_names)))
        q = q_prev
        for k, frame in enumerate(tips):
            q = out[k] = self.solve(frame, q, dt)
        return out

    def _bounds(self, q0: np.ndarray, dt: float | None) -> None:
        """This frame's box: the joint limits, within the rate limit of q0 for a known dt."""
        lb, ub = self._step.inputs[2], self._step.inputs[3]
        frac = self.config.solver.speed_limit
        if frac > 0.0 and dt is not None:
            most = (frac * dt) * self.model.velocity
            np.maximum(self.model.lower, q0 - most, out=lb)
            np.minimum(self.model.upper, q0 + most, out=ub)
        else:
            lb[:], ub[:] = self.model.lower, self.model.upper

    def _start(self, q0: np.ndarray) -> np.ndarray:
        """Where Gauss-Newton starts: q0, or a finished background answer when it is better."""
        if self._background is None:
            return q0
        done = self._background.poll()
        if done is None or self._submitted != self._generation:
            return q0
        if not done.success:
            self.counters.fallbacks_failed += 1
        lb, ub = self._step.inputs[2], self._step.inputs[3]
        candidate = np.clip(done.q, lb, ub)
        if self._objective(candidate) < self._objective(q0):
            self.counters.fallbacks_used += 1
            return candidate
        return q0

    def _objective(self, q: np.ndarray) -> float:
        """0.5 |r|^2 at q for the packed parameters (one step evaluation)."""
        self._step.inputs[0][:] = q
        self._step.inputs[4][0] = self._stop.delta0
        self._step()
        return float(self._step.outputs[1][0])

    def _solve_gn(self, q0: np.ndarray, t0: float) -> np.ndarray:
        res = gauss_newton.solve(self._step, q0, self._stop)
        q = np.clip(res.q, self._step.inputs[2], self._step.inputs[3], out=res.q)
        out = self._step.outputs
        self.status = self._status(
            res.converged, "gn", False, res.reason, res.iterations, out[1][0], out[4], t0
        )
        if res.converged:
            return q
        self.counters.failures += 1
        if not self.config.solver.fallback:
            return q
        first = self.status
        if self._background is not None:  # this frame keeps its posture; ipopt works on
            inputs = self._step.inputs
            sent = self._background.submit(q, inputs[1], inputs[2], inputs[3])
            if sent:
                self._submitted = self._generation
            later = "ipopt in the background" if sent else "ipopt busy or starting"
            self.status = first.replace(fallback=sent, reason=f"{res.reason}; {later}")
            return q
        # From the Gauss-Newton end point: no worse than q0, and usually close.
        q_ip = self._solve_nlp("ipopt", q, self._step.inputs[1].copy(), True, t0)
        if self.status.success or self.status.objective < first.objective:
            return q_ip
        self.status = first.replace(fallback=True, time_s=self.status.time_s)
        return q  # ipopt did no better: keep the Gauss-Newton answer

    def _solve_nlp(
        self, name: str, q0: np.ndarray, params: np.ndarray, fallback: bool, t0: float
    ) -> np.ndarray:
        nlp = self._nlps.get(name)
        if nlp is None:
            nlp = self._nlps[name] = build_nlp(self.problem, name, self.config.solver)
        lb, ub = self._step.inputs[2].copy(), self._step.inputs[3].copy()
        sol = nlp.solver(x0=q0, p=params, lbx=lb, ubx=ub)
        stats = nlp.solver.stats()
        q = np.clip(np.asarray(sol["x"]).ravel(), lb, ub)
        success = bool(stats.get("success", False))
        if fallback and not success:
            self.counters.fallbacks_failed += 1
        self.status = self._status(
            success,
            name,
            fallback,
            str(stats.get("return_status", "")),
            int(stats.get("iter_count", 0)),
            float(sol["f"]),
            np.asarray(nlp.diagnostics(q, params)).ravel(),
            t0,
        )
        return q

    def _status(
        self,
        success: bool,
        method: str,
        fallback: bool,
        reason: str,
        iterations: int,
        objective: float,
        diag: np.ndarray,
        t0: float,
    ) -> SolveStatus:
        k = len(self.config.couplings)
        return SolveStatus(
            success=success,
            method=method,
            fallback=fallback,
            reason=reason,
            iterations=iterations,
            objective=float(objective),
            time_s=time.perf_counter() - t0,
            tip_error=diag[0:5].copy(),
            vector_error=diag[5:9].copy(),
            direction_error=diag[9:14].copy(),
            coupling=diag[14 : 14 + k].copy(),
            out_of_reach=diag[14 + k : 19 + k].copy(),
        )


def _neutral(model: HandModel) -> np.ndarray:
    """A relaxed, slightly flexed posture (away from the straight-finger singularity)."""
    q = 0.3 * model.upper
    q[[i for i, n in enumerate(model.joint_names) if n.endswith("_AA")]] = 0.0
    return np.clip(q, model.lower, model.upper)


def _targets(tips: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    a = np.asarray(tips, dtype=np.float64)
    if a.shape == (5, 3):
        pos, dirs = a, None
    elif a.shape == (5, 4, 4):
        pos, dirs = a[:, :3, 3], a[:, :3, 2]
    else:
        raise ValueError(f"tips must be (5, 3) positions or (5, 4, 4) poses, got {a.shape}")
    if not np.all(np.isfinite(pos)) or (dirs is not None and not np.all(np.isfinite(dirs))):
        raise ValueError("tips contain NaN or infinite values")
    return pos, dirs


def _joints(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (22,) or not np.all(np.isfinite(q)):
        raise ValueError(f"q_prev must be 22 finite joint angles, got shape {q.shape}")
    return q
