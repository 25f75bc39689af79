"""The milestone scorer on hand-made rollouts, and its agreement with `uvta-score`."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import binomtest

from uvta.sim.evaluate import wilson_interval, write_table
from uvta.sim.milestones import score_rollout
from uvta.sim.mujoco_robot import RolloutLog, StepLog
from uvta.sim.mujoco_task import Layout
from uvta.training.score import main as score_main

HOME = np.array([0.35, 0.0])
BOWL = np.array([0.35, 0.25])
GRIP = frozenset({"thumb_pad", "index_pad", "middle_pad", "palm"})


def _step(t: float, cup_xyz: tuple[float, float, float], tilt_deg: float = 0.0,
          hand: frozenset[str] = frozenset(), table: bool = False) -> StepLog:  # fmt: skip
    cup = np.eye(4)
    cup[:3, :3] = Rotation.from_rotvec([-np.radians(tilt_deg), 0.0, 0.0]).as_matrix()
    cup[:3, 3] = cup_xyz
    z = np.zeros(22)
    return StepLog(t, np.eye(4), z, np.eye(4), z, {}, np.zeros(20), cup, hand, table)


def _log(full: bool, phases: list[tuple[int, dict]]) -> RolloutLog:
    """Concatenate phases of n steps each with the same cup state."""
    log = RolloutLog(Layout(HOME, BOWL, full))
    for n, state in phases:
        for _ in range(n):
            log.steps.append(_step(len(log.steps) / 30.0, **state))
    return log


NO_THUMB = frozenset({"index_pad", "middle_pad", "palm"})
ON_TABLE = {"cup_xyz": (0.35, 0.0, 0.0), "table": True}
GRIPPED = {"cup_xyz": (0.35, 0.0, 0.0), "table": True, "hand": GRIP}
LIFTED = {"cup_xyz": (0.35, 0.0, 0.10), "hand": GRIP}
AT_BOWL = {"cup_xyz": (0.35, 0.14, 0.12), "hand": GRIP}
POURING = {"cup_xyz": (0.35, 0.14, 0.17), "tilt_deg": 105.0, "hand": GRIP}
RELEASED = {"cup_xyz": (0.352, 0.003, 0.0), "table": True}


@pytest.mark.parametrize(
    ("full", "phases", "achieved"),
    [
        (True, [(20, ON_TABLE), (10, GRIPPED), (10, LIFTED), (10, AT_BOWL), (10, POURING)],
         ("contact", "draw", "transport", "dispense")),
        (True, [(10, GRIPPED), (10, LIFTED), (10, GRIPPED), (15, RELEASED)],  # put back: wrong
         ("contact", "draw")),
        (False, [(10, GRIPPED), (10, LIFTED), (10, GRIPPED), (15, RELEASED)],
         ("contact", "draw", "transport", "dispense")),
        (False, [(10, GRIPPED), (10, LIFTED), (10, GRIPPED), (5, RELEASED)],  # not let go long
         ("contact", "draw", "transport")),
        (False, [(10, GRIPPED), (10, LIFTED), (10, AT_BOWL), (10, POURING)],  # poured it: wrong
         ("contact", "draw")),
        (True, [(5, GRIPPED), (10, ON_TABLE)], ()),  # touched too briefly
        (True, [(10, {**GRIPPED, "hand": NO_THUMB}), (10, {**LIFTED, "hand": NO_THUMB})],
         ()),  # no thumb: no stable contact
        (True, [(10, GRIPPED), (20, GRIPPED)], ("contact",)),  # never lifted
        (True, [(10, GRIPPED), (10, LIFTED), (10, {"cup_xyz": (0.35, 0.0, 0.0), "tilt_deg": 90.0,
                                                    "table": True})], ("contact", "draw")),
    ],
)  # fmt: skip
def test_milestones_of_hand_made_rollouts(
    full: bool, phases: list[tuple[int, dict]], achieved: tuple[str, ...]
) -> None:
    score = score_rollout(_log(full, phases))
    assert score.achieved == achieved
    expected = {0: 0, 1: Fraction(1, 5), 2: Fraction(1, 2), 3: Fraction(7, 10), 4: Fraction(1)}
    assert score.score == expected[len(achieved)]


def test_the_table_is_what_uvta_score_reads(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    logs = [
        _log(True, [(10, GRIPPED), (10, LIFTED), (10, AT_BOWL), (10, POURING)]),  # 1.0
        _log(True, [(10, GRIPPED), (10, LIFTED), (10, GRIPPED)]),  # 0.5
        _log(False, [(10, GRIPPED), (10, LIFTED), (10, GRIPPED), (5, RELEASED)]),  # 0.7
        _log(False, [(10, ON_TABLE)]),  # 0
    ]
    write_table(tmp_path / "rollouts.csv", [score_rollout(log) for log in logs])
    assert score_main([str(tmp_path / "rollouts.csv"), "--tasks", "liquid_transfer"]) == 0
    out = capsys.readouterr().out
    assert "liquid_transfer      SR  55.0  (4 rollouts)" in out  # (1 + 0.5 + 0.7 + 0) / 4


@pytest.mark.parametrize(("k", "n"), [(0, 5), (3, 10), (17, 20), (20, 20)])
def test_interval_is_wilson_for_pass_fail(k: int, n: int) -> None:
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    lo, hi = wilson_interval(100.0 * k / n, n)
    assert lo == pytest.approx(100 * ci.low, abs=1e-6) and hi == pytest.approx(100 * ci.high)
