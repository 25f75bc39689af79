"""SharpaIK on a real hand's motion: smooth, within limits and rate, reach reported honestly.

The clip is MediaPipe keypoints of a real hand video turned into palm-frame fingertip targets
(../shared/data/hand_motion beside the repository, see its SOURCE.txt), tracker glitches
included. The bounds below are the numbers this solver had to meet: the fingertip error p95
of the solver before smoothing (23.58 mm uniform scale, 12.65 mm per-finger scale) plus
10 %, and dex-retargeting's position retargeting (0.5.0, its defaults without the output
low-pass filter) on the same targets: 5 and 7 frames with a joint step above 0.5 rad.
"""

from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import minimize

from uvta.ik import SharpaIK

CLIP = (
    Path(__file__).resolve().parents[2].parent
    / "shared"
    / "data"
    / "hand_motion"
    / "mediapipe_video_tips.npz"
)
TIP_P95_BEFORE = {"tips_uniform": 23.58e-3, "tips_per_finger": 12.65e-3}
DEX_STEPS_OVER_HALF_RAD = {"tips_uniform": 5, "tips_per_finger": 7}


@pytest.fixture(scope="module")
def clip() -> dict[str, np.ndarray]:
    if not CLIP.exists():
        pytest.skip("the real hand clip is not in ../shared/data/hand_motion/ beside the repo")
    data = np.load(CLIP)
    return {k: np.asarray(data[k], dtype=np.float64) for k in TIP_P95_BEFORE}


@pytest.fixture(scope="module")
def solved(clip: dict[str, np.ndarray], solver: SharpaIK) -> dict[str, tuple]:
    out = {}
    for name, tips in clip.items():
        solver.reset()
        q, beyond, err = (
            np.empty((len(tips), 22)),
            np.empty((len(tips), 5)),
            np.empty((len(tips), 5)),
        )
        for k, frame in enumerate(tips):
            q[k] = solver.solve(frame, dt=1.0 / 30.0)  # the clip's frame rate
            beyond[k], err[k] = solver.status.out_of_reach, solver.status.tip_error
        out[name] = (q, beyond, err)
    return out


@pytest.mark.parametrize("name", list(TIP_P95_BEFORE))
def test_smooth_and_accurate_on_real_motion(
    name: str, clip: dict, solved: dict, solver: SharpaIK
) -> None:
    tips, (q, _, _) = clip[name], solved[name]
    step = np.abs(np.diff(q, axis=0)).max(axis=1)
    still = steps_where_still(tips, q)
    assert len(still) > 300  # the clip has plenty of quiet frames to hold this on
    assert not np.any(still > 0.5)
    assert (step > 0.5).sum() <= DEX_STEPS_OVER_HALF_RAD[name]
    err = np.linalg.norm(solver.model.tips(q) - tips, axis=-1)
    assert np.percentile(err, 95) <= 1.1 * TIP_P95_BEFORE[name]
    assert np.all(q >= solver.model.lower) and np.all(q <= solver.model.upper)


def steps_where_still(tips: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The largest joint step (rad) of each frame where no fingertip target moved 5 mm."""
    step = np.abs(np.diff(q, axis=0)).max(axis=1)
    still = np.linalg.norm(np.diff(tips, axis=0), axis=-1).max(axis=1) < 0.005
    return step[still]


@pytest.mark.parametrize("name", list(TIP_P95_BEFORE))
def test_the_obvious_call_is_as_smooth_and_accurate_as_with_dt(
    name: str, clip: dict, solved: dict, solver: SharpaIK
) -> None:
    # solve(tips, q_prev) frame by frame, no dt: the nominal frame period (the config's
    # 30 Hz, the clip's rate) holds the rate limit; one-off solves of the same frames do not.
    tips, q_dt = clip[name], solved[name][0]
    assert solver.config.weights.frame_dt == pytest.approx(1.0 / 30.0)
    q, q_one_off = np.empty_like(q_dt), np.empty_like(q_dt)
    for out, kw in ((q, {}), (q_one_off, {"one_off": True})):
        solver.reset()
        q_prev = None
        for k, frame in enumerate(tips):
            q_prev = out[k] = solver.solve(frame, q_prev, **kw)
    assert steps_where_still(tips, q).max() <= 0.5
    # over the whole clip (glitches included): as few steps over 0.5 rad as with dt, where
    # the one-off solves take many more
    over = [int((np.abs(np.diff(x, axis=0)).max(axis=1) > 0.5).sum()) for x in (q, q_dt)]
    assert over[0] == over[1] <= DEX_STEPS_OVER_HALF_RAD[name]
    assert (np.abs(np.diff(q_one_off, axis=0)).max(axis=1) > 0.5).sum() > 3 * over[0] + 5
    err, err_dt = (np.linalg.norm(solver.model.tips(x) - tips, axis=-1) for x in (q, q_dt))
    assert np.percentile(err, 95) == pytest.approx(np.percentile(err_dt, 95), abs=1e-6)
    assert err.mean() == pytest.approx(err_dt.mean(), abs=1e-6)


@pytest.mark.parametrize("name", list(TIP_P95_BEFORE))
def test_rate_limit_holds_at_the_joint_velocity_limits(
    name: str, solved: dict, solver: SharpaIK
) -> None:
    q = solved[name][0]
    most = (
        solver.config.solver.speed_limit * solver.model.velocity / 30.0  # the clip: dt = 1/30 s
    )
    assert np.all(np.abs(np.diff(q, axis=0)) <= most + 1e-9)


@pytest.fixture(scope="module")
def reach(solver: SharpaIK) -> tuple[np.ndarray, np.ndarray]:
    """(base (5, 3), radius (5,)) recomputed from the URDF chains: each finger's first joint
    and the longest reach scipy finds from the straight finger and random postures."""
    base = np.array([chain[0].origin[:3, 3] for chain in solver.model.chains])
    lo, hi = solver.model.lower, solver.model.upper
    rng = np.random.default_rng(1)
    radius = np.zeros(5)
    for f, chain in enumerate(solver.model.chains):
        joints = [s.joint for s in chain if s.joint >= 0]

        def minus_reach(x: np.ndarray, f: int = f, joints: list = joints) -> float:
            q = np.zeros(22)
            q[joints] = x
            return -float(np.linalg.norm(solver.model.tips(q)[f] - base[f]))

        bounds = list(zip(lo[joints], hi[joints], strict=True))
        for x0 in [
            np.clip(0.0, lo[joints], hi[joints]),
            *rng.uniform(lo[joints], hi[joints], (3, len(joints))),
        ]:
            res = minimize(minus_reach, x0, bounds=bounds, method="L-BFGS-B")
            radius[f] = max(radius[f], -res.fun)
    return base, radius


@pytest.mark.parametrize("name", list(TIP_P95_BEFORE))
def test_out_of_reach_is_a_lower_bound_of_the_tip_error(
    name: str, clip: dict, solved: dict, reach: tuple[np.ndarray, np.ndarray]
) -> None:
    tips, (_, beyond, err) = clip[name], solved[name]
    base, radius = reach
    expected = np.maximum(np.linalg.norm(tips - base, axis=-1) - radius, 0.0)
    assert np.allclose(beyond, expected, atol=0.1e-3)
    assert 0.05 < (beyond > 0).mean() < 0.5  # the human's fingers are longer, at times
    # No posture gets a fingertip closer than its reach ball allows.
    assert np.all(err >= beyond - 1e-6)


def test_a_target_leaving_reach_keeps_the_posture_continuous(solver: SharpaIK) -> None:
    # The middle fingertip moves out along its finger, from well inside its reach to 40 mm
    # beyond, 1 mm a frame, the other fingers still: no rate limit (one-off solves), so any
    # smoothness is the problem's own.
    q_open = np.clip(0.15 * solver.model.upper, solver.model.lower, solver.model.upper)
    tips = solver.model.tips(q_open)
    base = solver.model.chains[2][0].origin[:3, 3]
    direction = (tips[2] - base) / np.linalg.norm(tips[2] - base)
    solver.reset()
    q_prev, steps, beyond = None, [], []
    for d in np.arange(-0.02, 0.04, 0.001):
        frame = tips.copy()
        frame[2] = tips[2] + d * direction
        q = solver.solve(frame, one_off=True)
        if q_prev is not None:
            steps.append(np.abs(q - q_prev).max())
        beyond.append(solver.status.out_of_reach[2])
        q_prev = q
    # No flip between bent solutions (those are 0.6 rad and more). Straightening the last
    # millimetres takes the largest steps, as the reach of a nearly straight finger grows
    # only with the square of its flexion; beyond reach the posture stays put.
    assert max(steps) < 0.3
    assert max(steps[-30:]) < 0.03
    assert beyond[0] == 0.0 and beyond[-1] > 0.02
    assert np.all(np.diff(beyond) >= -1e-9)
    # Far out of reach the finger is straight, pointing at the target.
    straight = solver.model.tips(q_prev)[2]
    assert np.linalg.norm(np.cross(straight - base, direction)) < 2e-3
