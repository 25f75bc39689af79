"""Automatic scoring of a simulated liquid-transfer rollout on the task's milestones.

The milestone keys and scores are `uvta.training.score`'s (contact 0.2, draw 0.5, transport
0.7, dispense 1.0); what each means in the cup task:

- contact: the thumb's pad and at least one finger pad on the cup for 0.2 s;
- draw: the cup lifted off the table (base 3 cm up) in the hand;
- transport: the right decision for the fill: a full cup carried to the bowl (over it,
  clear of its rim), an empty one put back upright on the table without visiting the bowl;
- dispense: the full cup tipped over the bowl (75 degrees, its mouth above the bowl), or the
  empty one let go of (no hand contact for 0.3 s) standing within 5 cm of its home.

Milestones count in order: each needs the one before it. A rollout scores its best one
(`uvta.training.score.rollout_score`).
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from uvta.hand import FINGERS
from uvta.sim.mujoco_model import pad_geom_name
from uvta.sim.mujoco_robot import RolloutLog
from uvta.sim.mujoco_task import BOWL_HEIGHT, BOWL_RADIUS, CONTROL_HZ
from uvta.sim.scene import CUP_HEIGHT
from uvta.training.score import MILESTONES, rollout_score

TASK = "liquid_transfer"
KEYS = tuple(MILESTONES[TASK])  # contact, draw, transport, dispense
CONTACT_S = 0.2
RELEASE_S = 0.3
LIFT_M = 0.03
NEAR_BOWL_M = BOWL_RADIUS + 0.06  # the cup's axis this close to the bowl's: at the bowl
POUR_TILT_DEG = 75.0
UPRIGHT_DEG = 20.0
HOME_M = 0.05
_THUMB_PAD = pad_geom_name("thumb")
_FINGER_PADS = tuple(pad_geom_name(f) for f in FINGERS[1:])


@dataclass(frozen=True)
class Score:
    """The milestones one rollout achieved (in order) and its score."""

    achieved: tuple[str, ...]
    score: Fraction
    full: bool
    #: The branch taken once the cup was lifted: True if it went to the bowl (pour), False if
    #: not (put back), None if it was never lifted. Right when it equals `full`.
    to_bowl: bool | None = None

    @property
    def decided_right(self) -> bool | None:
        """Whether a lifted cup took its fill's branch (None: never lifted)."""
        return None if self.to_bowl is None else self.to_bowl == self.full


def decision(scores: list[Score]) -> tuple[int, int]:
    """(how many lifted cups took their fill's branch, how many were lifted): pour a full cup,
    put an empty one back. A touch-blind policy can only guess the branch."""
    lifted = [s.decided_right for s in scores if s.decided_right is not None]
    return sum(lifted), len(lifted)


def _tilt_deg(cup: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(cup[2, 2], -1.0, 1.0))))


def _run_end(flags: np.ndarray, n: int) -> int:
    """Index at which `flags` has first been true for n consecutive steps, or -1."""
    run = 0
    for i, f in enumerate(flags):
        run = run + 1 if f else 0
        if run >= n:
            return i
    return -1


def score_rollout(log: RolloutLog) -> Score:
    """Score one logged rollout on the liquid-transfer milestones."""
    steps, lay = log.steps, log.layout
    bowl = np.asarray(lay.bowl_xy, float)
    home = np.asarray(lay.cup_xy, float)
    achieved: list[str] = []
    grip = np.array([(_THUMB_PAD in s.hand_on_cup) and any(p in s.hand_on_cup
                     for p in _FINGER_PADS) for s in steps])  # fmt: skip
    i = _run_end(grip, round(CONTACT_S * CONTROL_HZ))
    if i < 0:
        return _done(achieved, lay.full)
    achieved.append("contact")
    lifted = [k for k in range(i, len(steps)) if steps[k].cup[2, 3] > LIFT_M
              and steps[k].hand_on_cup and not steps[k].cup_on_table]  # fmt: skip
    if not lifted:
        return _done(achieved, lay.full)
    achieved.append("draw")
    after = steps[lifted[0] :]
    axis_xy = [s.cup[:2, 3] + s.cup[:2, 2] * CUP_HEIGHT / 2 for s in after]
    at_bowl = np.array([np.linalg.norm(p - bowl) < NEAR_BOWL_M for p in axis_xy])
    to_bowl = bool(at_bowl.any())
    if lay.full:
        over = [k for k, s in enumerate(after) if at_bowl[k] and s.cup[2, 3] > BOWL_HEIGHT]
        if not over:
            return _done(achieved, lay.full, to_bowl)
        achieved.append("transport")
        for s in after[over[0] :]:
            mouth = s.cup[:3, 3] + s.cup[:3, 2] * CUP_HEIGHT
            if (_tilt_deg(s.cup) >= POUR_TILT_DEG and mouth[2] > BOWL_HEIGHT
                    and np.linalg.norm(mouth[:2] - bowl) < BOWL_RADIUS):  # fmt: skip
                achieved.append("dispense")
                break
        return _done(achieved, lay.full, to_bowl)
    down = [k for k, s in enumerate(after) if s.cup_on_table and s.cup[2, 3] < 0.01
            and _tilt_deg(s.cup) < UPRIGHT_DEG]  # fmt: skip
    if not down or at_bowl[: down[0] + 1].any():
        return _done(achieved, lay.full, to_bowl)
    achieved.append("transport")
    rest = after[down[0] :]
    free = np.array([not s.hand_on_cup and s.cup_on_table and _tilt_deg(s.cup) < UPRIGHT_DEG
                     and np.linalg.norm(s.cup[:2, 3] - home) < HOME_M
                     for s in rest])  # fmt: skip
    if _run_end(free, round(RELEASE_S * CONTROL_HZ)) >= 0 and not at_bowl.any():
        achieved.append("dispense")
    return _done(achieved, lay.full, to_bowl)


def _done(achieved: list[str], full: bool, to_bowl: bool | None = None) -> Score:
    return Score(tuple(achieved), rollout_score(TASK, achieved), full, to_bowl)


__all__ = ["KEYS", "TASK", "Score", "score_rollout"]
