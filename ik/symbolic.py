"""The hand's fingertip kinematics as CasADi expressions, from the parsed URDF chains.

pytorch-kinematics costs ~0.3 ms per pose and more per Jacobian: too slow inside a per-frame
optimizer. The same chains as SX expressions give FK and exact Jacobians that CasADi can
differentiate, simplify and compile.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from uvta.ik.hand import HandModel


def rotation(axis: np.ndarray, angle: ca.SX) -> ca.SX:
    """3x3 rotation about a constant unit axis; exact zeros for coordinate axes."""
    c, s = ca.cos(angle), ca.sin(angle)
    k = np.flatnonzero(np.abs(axis) > 1e-12)
    if len(k) == 1:  # a coordinate axis (the Sharpa joints all turn about z)
        i = int(k[0])
        sign = float(np.sign(axis[i]))
        a, b = (i + 1) % 3, (i + 2) % 3
        r = ca.SX.eye(3)
        r[a, a], r[b, b] = c, c
        r[b, a], r[a, b] = sign * s, -sign * s
        return r
    kx = ca.DM([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return c * ca.DM.eye(3) + s * kx + (1.0 - c) * ca.DM(np.outer(axis, axis))


def fingertip_frames(model: HandModel, q: ca.SX) -> list[tuple[ca.SX, ca.SX]]:
    """(position (3,), rotation (3, 3)) of each fingertip in the palm frame, as SX of q."""
    frames = []
    for chain in model.chains:
        r = ca.SX.eye(3)
        p = ca.SX.zeros(3)
        for step in chain:
            p = p + r @ ca.DM(step.origin[:3, 3])
            r = r @ ca.DM(step.origin[:3, :3])
            if step.joint >= 0:
                r = r @ rotation(step.axis, q[step.joint])
        frames.append((p, r))
    return frames


def fk_function(model: HandModel) -> ca.Function:
    """CasADi Function q (22) -> (tips (3, 5) positions, dirs (3, 5) fingertip z axes)."""
    q = ca.SX.sym("q", len(model.joint_names))
    frames = fingertip_frames(model, q)
    tips = ca.horzcat(*[p for p, _ in frames])
    dirs = ca.horzcat(*[r[:, 2] for _, r in frames])
    return ca.Function("hand_fk", [q], [tips, dirs], ["q"], ["tips", "dirs"])
