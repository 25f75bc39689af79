"""The retargeting problem as a CasADi least-squares residual r(q; p).

Parameters p, packed by `pack_params`: the five target fingertip positions (m, palm frame),
five target fingertip directions (unit, zero when unknown), the direction switch (0 or 1),
the reference joint vector for the temporal term (the previous solution) and that term's
weight (mm per rad, set per frame from the time step). Terms, each a block of r (millimetre
units, see `uvta.ik.config`):

- fingertip positions, each target first clamped to its finger's reach (`Reach`): beyond
  it the finger points straight at the target, and the other terms, not a growing
  position residual, decide the rest of the posture, so it stays continuous;
- thumb-to-finger vectors, weighted up as the target pinch closes, so that a human pinch
  stays a pinch on a hand of another size;
- fingertip directions (low weight, only with target poses);
- soft linear couplings from the config;
- a pull towards the previous solution, scaled so that a joint step at a physical joint
  speed costs as much as a millimetre of fingertip error (it also fixes the redundant
  directions).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from uvta.ik.config import RetargetConfig
from uvta.ik.hand import HandModel
from uvta.ik.symbolic import fingertip_frames

N_PARAMS = 15 + 15 + 1 + 22 + 1
MM = 1000.0  # residuals in millimetres
REACH_SAMPLES = 4000  # random postures that measure each finger's reach...
REACH_CLIMB = 150  # ...and the hill-climbing steps that refine the farthest


@dataclass(frozen=True)
class Reach:
    """Each finger's reach: a ball about its first joint that holds every fingertip position.

    A target further from `base` than `radius` cannot be reached by any posture; how much
    further is what `beyond` reports. (Closer targets may still be out of the joint limits'
    cone; their tip error says so.)
    """

    base: np.ndarray  # (5, 3) m, first joint of each finger, palm frame
    radius: np.ndarray  # (5,) m

    def beyond(self, tips: np.ndarray) -> np.ndarray:
        """(5,) m: how far each target (5, 3) lies beyond its finger's reach (0 within)."""
        return np.maximum(np.linalg.norm(tips - self.base, axis=-1) - self.radius, 0.0)

    def beyond_sx(self, tips: ca.SX) -> list[ca.SX]:
        """`beyond` of targets (3, 5) as CasADi expressions, one per finger."""
        return [
            ca.fmax(ca.norm_2(tips[:, f] - ca.DM(self.base[f])) - self.radius[f], 0.0)
            for f in range(5)
        ]

    def clamp(self, tips: ca.SX) -> ca.SX:
        """Targets (3, 5) moved towards their finger's base onto the reach ball when outside."""
        cols = []
        for f in range(5):
            base = ca.DM(self.base[f])
            d = tips[:, f] - base
            n = ca.norm_2(d)
            cols.append(base + d * ca.fmin(1.0, self.radius[f] / ca.fmax(n, 1e-9)))
        return ca.horzcat(*cols)


def measure_reach(model: HandModel, seed: int = 0) -> Reach:
    """The reach balls of `model`: the farthest fingertip of random postures within the
    limits and the straight fingers, then climbed to the farthest nearby posture."""
    rng = np.random.default_rng(seed)
    n = len(model.joint_names)
    base = np.array([chain[0].origin[:3, 3] for chain in model.chains])
    q = rng.uniform(model.lower, model.upper, (REACH_SAMPLES, n))
    q = np.vstack([q, np.clip(np.zeros(n), model.lower, model.upper)])
    dist = np.linalg.norm(model.tips(q) - base, axis=-1)  # (samples, 5)
    best = q[np.argmax(dist, axis=0)]  # (5, 22): finger f's farthest posture in row f
    radius = dist.max(axis=0)
    rows = np.arange(5)
    for scale in np.geomspace(0.2, 1e-4, REACH_CLIMB):  # random-restart-free hill climb
        trial = np.clip(best + rng.normal(0.0, scale, best.shape), model.lower, model.upper)
        d = np.linalg.norm(model.tips(trial)[rows, rows] - base, axis=-1)
        better = d > radius
        best[better], radius[better] = trial[better], d[better]
    return Reach(base, radius)


@dataclass(frozen=True)
class Problem:
    """Symbolic pieces of the IK problem, built once per (model, config)."""

    q: ca.SX  # (22,) decision variables
    p: ca.SX  # (N_PARAMS,) parameters
    residual: ca.SX  # (m,) stacked weighted residuals
    blocks: dict[str, slice]  # which rows of `residual` belong to which term
    diagnostics: ca.SX  # unweighted errors: tips, vectors, directions, couplings, reach
    lower: np.ndarray
    upper: np.ndarray
    reach: Reach

    @property
    def objective(self) -> ca.SX:
        """0.5 * |r|^2."""
        return 0.5 * ca.sumsqr(self.residual)


def pack_params(
    tips: np.ndarray,
    dirs: np.ndarray | None,
    q_ref: np.ndarray,
    temporal: float,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """Parameters for targets (5, 3), optional directions (5, 3), q_ref (22,) and the
    temporal weight (mm per rad)."""
    p = np.empty(N_PARAMS) if out is None else out
    p[0:15] = np.asarray(tips, dtype=np.float64).reshape(15)
    if dirs is None:
        p[15:30] = 0.0
        p[30] = 0.0
    else:
        p[15:30] = np.asarray(dirs, dtype=np.float64).reshape(15)
        p[30] = 1.0
    p[31:53] = q_ref
    p[53] = temporal
    return p


def build_problem(model: HandModel, config: RetargetConfig) -> Problem:
    """Stack the weighted residual terms of the IK for `model` under `config`."""
    w = config.weights
    n = len(model.joint_names)
    q = ca.SX.sym("q", n)
    p = ca.SX.sym("p", N_PARAMS)
    target = ca.reshape(p[0:15], 3, 5)  # column f = finger f (row-major (5, 3) input)
    target_dir = ca.reshape(p[15:30], 3, 5)
    dir_on = p[30]
    q_ref = p[31:53]
    temporal = p[53]
    reach = measure_reach(model)
    reachable = reach.clamp(target)

    frames = fingertip_frames(model, q)
    terms: list[tuple[str, ca.SX]] = []
    pos = [w.position * MM * (frames[f][0] - reachable[:, f]) for f in range(5)]
    terms.append(("position", ca.vertcat(*pos)))

    vec = []
    t0 = target[:, 0]
    span = max(w.pinch_far - w.pinch_near, 1e-9)
    for f in range(1, 5):
        d = ca.norm_2(target[:, f] - t0)
        closing = ca.fmin(ca.fmax((w.pinch_far - d) / span, 0.0), 1.0)
        weight = w.vector + w.pinch * closing
        err = (frames[f][0] - frames[0][0]) - (target[:, f] - t0)
        vec.append(weight * MM * err)
    terms.append(("vector", ca.vertcat(*vec)))

    dirs = [w.direction * dir_on * (frames[f][1][:, 2] - target_dir[:, f]) for f in range(5)]
    terms.append(("direction", ca.vertcat(*dirs)))

    coupling = [
        sum(coef * q[model.joint_names.index(j)] for j, coef in c.coefficients.items()) - c.offset
        for c in config.couplings
    ]
    if coupling:
        rows = [c.weight * e for c, e in zip(config.couplings, coupling, strict=True)]
        terms.append(("coupling", ca.vertcat(*rows)))

    terms.append(("temporal", temporal * (q - q_ref)))

    diag = [ca.norm_2(frames[f][0] - target[:, f]) for f in range(5)]
    diag += [ca.norm_2((frames[f][0] - frames[0][0]) - (target[:, f] - t0)) for f in range(1, 5)]
    # The angle between the z axes, from their chord (a unit target; 0 without poses).
    chord = [ca.fmin(ca.norm_2(frames[f][1][:, 2] - target_dir[:, f]), 2.0) for f in range(5)]
    diag += [dir_on * 2.0 * ca.asin(0.5 * c) for c in chord]
    diag += coupling
    diag += reach.beyond_sx(target)

    blocks = {}
    start = 0
    for name, expr in terms:
        blocks[name] = slice(start, start + expr.shape[0])
        start += expr.shape[0]
    residual = ca.vertcat(*[e for _, e in terms])
    return Problem(
        q, p, residual, blocks, ca.vertcat(*diag), model.lower.copy(), model.upper.copy(), reach
    )
