"""SharpaIK: accuracy on reachable targets, compromises out of reach, fallback, API."""

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from uvta.hand import JOINT_NAMES
from uvta.ik import SharpaIK
from uvta.ik.compiled import compiler_available
from uvta.ik.config import RetargetConfigError, load_config
from uvta.ik.exo_fk import load_exo
from uvta.ik.gauss_newton import build_step
from uvta.sim.scene import Scene


def tip_errors(ik: SharpaIK, q: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Fingertip position errors (N, 5), metres, from the NumPy FK (not the solver's own)."""
    return np.linalg.norm(ik.model.tips(q) - targets, axis=-1)


def cold(ik: SharpaIK, target: np.ndarray) -> np.ndarray:
    """A solve from the neutral posture with no history (what a first frame gets)."""
    ik.reset()
    return ik.solve(target)


def within_limits(ik: SharpaIK, q: np.ndarray) -> bool:
    return bool(np.all(q >= ik.model.lower) and np.all(q <= ik.model.upper))


def test_random_reachable_targets_cold_start(solver: SharpaIK) -> None:
    rng = np.random.default_rng(11)
    q_true = rng.uniform(solver.model.lower, solver.model.upper, (150, 22))
    targets = solver.model.tips(q_true)
    q = np.array([cold(solver, t) for t in targets])
    err = tip_errors(solver, q, targets)
    assert err.mean() <= 0.3e-3 and np.percentile(err, 95) <= 0.5e-3
    assert within_limits(solver, q)


def test_smooth_30hz_trajectory_warm_started(solver: SharpaIK) -> None:
    scene = Scene()
    times = np.arange(0.0, 10.0, 1.0 / 30.0)
    q_true = np.clip([scene.joints(t) for t in times], solver.model.lower, solver.model.upper)
    targets = solver.model.tips(q_true)
    solver.reset()
    q = solver.solve_sequence(targets)
    err = tip_errors(solver, q, targets)
    assert err.mean() <= 0.3e-3 and np.percentile(err, 95) <= 0.5e-3
    assert within_limits(solver, q)
    # The solver's own report agrees with the FK, and the thumb-finger vectors hold too.
    assert np.allclose(solver.status.tip_error, err[-1], atol=1e-9)
    assert solver.status.success and solver.status.vector_error.max() < 0.5e-3
    assert solver.status.coupling.shape == (len(solver.config.couplings),)


def test_target_poses_also_match_fingertip_directions(solver: SharpaIK) -> None:
    rng = np.random.default_rng(12)
    q_true = rng.uniform(solver.model.lower, solver.model.upper, (40, 22))
    poses = solver.model.fk(q_true)
    q = np.array([cold(solver, p) for p in poses])
    err = tip_errors(solver, q, poses[:, :, :3, 3])
    assert err.mean() <= 0.3e-3 and np.percentile(err, 95) <= 0.5e-3
    dirs = solver.model.fk(q)[:, :, :3, 2]
    assert np.median(np.linalg.norm(dirs - poses[:, :, :3, 2], axis=-1)) < 0.05


def pinches(ik: SharpaIK) -> list[tuple[int, np.ndarray]]:
    """Robot postures with the thumb about 12 mm from one finger: (finger, q)."""
    out = []
    for f in (1, 2, 3, 4):
        tips = ik.model.tips(ik.neutral)
        tips[0] = tips[f] + [0.012, 0.0, 0.0]  # the thumb pad just palmar of the finger's
        out.append((f, ik.solve(tips, ik.neutral, one_off=True)))
    return out


def test_unreachable_human_pinch_stays_a_pinch_in_bounded_time(solver: SharpaIK) -> None:
    ipopt = SharpaIK(config=solver.config, method="ipopt", compile=False)
    for f, q_pinch in pinches(solver):
        robot = solver.model.tips(q_pinch)
        human = 1.15 * robot  # a larger hand: fingertips further from the palm
        d_human = np.linalg.norm(human[0] - human[f])
        assert d_human < 0.030
        t0 = time.perf_counter()
        q = solver.solve(human, q_pinch, one_off=True)
        assert time.perf_counter() - t0 < 0.5
        assert solver.status.tip_error.max() > 0.005  # really out of reach
        tips = solver.model.tips(q)
        d_robot = np.linalg.norm(tips[0] - tips[f])
        assert d_robot < 0.030
        assert abs(d_robot - d_human) < 0.003  # the pinch keeps its size (~8 mm more without)
        assert within_limits(solver, q)
        # The best compromise: no worse than ipopt on the same problem from the same start.
        ipopt.solve(human, q_pinch, one_off=True)
        assert solver.status.objective <= 1.01 * ipopt.status.objective + 1e-3


def test_exo_demonstration_retargets_without_failures(solver: SharpaIK) -> None:
    scene, exo = Scene(), load_exo()
    poses = exo.fingertip_poses(np.array([scene.joints(t) for t in np.arange(0, 8, 1 / 30)]))
    solver.reset()
    failures = solver.counters.failures
    q = solver.solve_sequence(poses)
    assert within_limits(solver, q)
    assert solver.counters.failures == failures
    assert tip_errors(solver, q, poses[:, :, :3, 3]).max() < 0.03


def test_a_failed_solve_falls_back_to_ipopt_and_says_so(ik_cache: Path) -> None:
    cfg = load_config()
    ik = SharpaIK(config=replace(cfg, solver=replace(cfg.solver, max_iter=1)), cache_dir=ik_cache)
    target = ik.model.tips(np.clip(ik.model.upper * 0.8, ik.model.lower, ik.model.upper))
    q = cold(ik, target)
    s = ik.status
    assert s.fallback and s.method == "ipopt" and s.success
    assert ik.counters.failures == 1 and ik.counters.fallbacks_failed == 0
    assert tip_errors(ik, q, target).max() < 0.5e-3
    no_fallback = SharpaIK(
        config=replace(cfg, solver=replace(cfg.solver, max_iter=1, fallback=False)),
        cache_dir=ik_cache,
    )
    cold(no_fallback, target)
    assert not no_fallback.status.success and no_fallback.status.reason == "max_iter"
    assert not no_fallback.status.fallback and no_fallback.counters.failures == 1


def test_background_fallback_never_holds_a_frame(ik_cache: Path) -> None:
    cfg = load_config()
    one_step = replace(cfg, solver=replace(cfg.solver, max_iter=1))  # every solve fails
    ik = SharpaIK(config=one_step, cache_dir=ik_cache)
    no_fallback = replace(one_step, solver=replace(one_step.solver, fallback=False))
    twin = SharpaIK(config=no_fallback, cache_dir=ik_cache)
    ik.background_fallback = True
    assert ik.background is not None
    ik.background.start(wait=True)  # as after the first failure of a stream
    try:
        target = ik.model.tips(np.clip(ik.model.upper * 0.8, ik.model.lower, ik.model.upper))
        ik.reset()
        twin.reset()
        t0 = time.perf_counter()
        q1 = ik.solve(target)
        took = time.perf_counter() - t0
        assert np.array_equal(q1, twin.solve(target))  # the frame keeps Gauss-Newton's posture
        assert ik.status.fallback and ik.status.method == "gn" and not ik.status.success
        assert "background" in ik.status.reason
        # ipopt alone takes longer than that frame did (11-93 ms on bad frames).
        ipopt = SharpaIK(config=one_step, method="ipopt", compile=False)
        t0 = time.perf_counter()
        ipopt.solve(target)
        assert took < time.perf_counter() - t0
        assert ik.background.wait(60.0)
        # The next frame (a second later: no rate limit in the way) starts from ipopt's
        # answer, and its one Gauss-Newton step lands on target.
        q2, q2_twin = ik.solve(target, dt=1.0), twin.solve(target, dt=1.0)
        assert ik.counters.fallbacks_used == 1 and ik.counters.fallbacks_failed == 0
        assert tip_errors(ik, q2, target).max() < 0.5e-3
        assert tip_errors(ik, q2_twin, target).max() > 2e-3  # without it, still far
        # After reset an answer for the old stream is not used.
        ik.reset()
        ik.solve(target)
        assert ik.background.wait(60.0)
        ik.reset()
        ik.solve(target)
        assert ik.counters.fallbacks_used == 1
    finally:
        ik.close()
    assert ik.background is None


def test_interpreted_and_compiled_steps_agree(solver: SharpaIK) -> None:
    if not compiler_available():
        pytest.skip("no C compiler on PATH: only the interpreted step exists here")
    assert solver.compiled
    slow = SharpaIK(compile=False)
    assert not slow.compiled
    rng = np.random.default_rng(13)
    for q_true in rng.uniform(solver.model.lower, solver.model.upper, (3, 22)):
        target = solver.model.tips(q_true)
        a = solver.solve(target, solver.neutral, one_off=True)
        b = slow.solve(target, solver.neutral, one_off=True)
        assert np.abs(a - b).max() < 1e-6


def test_no_compiler_means_interpreted(monkeypatch: pytest.MonkeyPatch, solver: SharpaIK) -> None:
    monkeypatch.setenv("CC", "no-such-compiler")
    step, qpsol = build_step(solver.problem, "daqp", compile=True, cache_dir=None)
    assert not step.compiled and qpsol == "daqp"


def test_api_shapes_names_and_errors(solver: SharpaIK) -> None:
    assert solver.joint_names == JOINT_NAMES
    q = solver.neutral
    assert np.allclose(solver.fk(q), solver.model.tips(q), atol=1e-12)
    targets = solver.model.tips(np.stack([q, q * 1.1]))
    seq = solver.solve_sequence(targets, q)
    assert seq.shape == (2, 22)
    assert np.array_equal(seq[1], solver.solve(targets[1], seq[0]))
    with pytest.raises(ValueError, match=r"\(5, 3\)"):
        solver.solve(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="NaN"):
        solver.solve(np.full((5, 3), np.nan))
    with pytest.raises(ValueError, match="22"):
        solver.solve(targets[0], np.zeros(21))


def test_vendor_urdf_gives_the_same_answers(
    reference_urdf: Path, solver: SharpaIK, ik_cache: Path
) -> None:
    vendor = SharpaIK(urdf=reference_urdf, cache_dir=ik_cache)
    target = solver.model.tips(solver.neutral * 1.3)
    assert (
        np.abs(
            vendor.solve(target, solver.neutral, one_off=True)
            - solver.solve(target, solver.neutral, one_off=True)
        ).max()
        < 1e-9
    )


def test_config_errors_name_file_and_key(tmp_path: Path) -> None:
    bad = tmp_path / "r.toml"
    bad.write_text("[weights]\nposition = 'a lot'\n")
    with pytest.raises(RetargetConfigError, match=r"position = .* must be a number"):
        load_config(bad)
    bad.write_text('[[coupling]]\nname = "x"\njoints = { thumb_XYZ = 1.0 }\n')
    with pytest.raises(RetargetConfigError, match="unknown joint 'thumb_XYZ'"):
        load_config(bad)
    bad.write_text("[solver]\nqpsol = 'osqp'\n")
    with pytest.raises(RetargetConfigError, match="qpsol"):
        load_config(bad)
    bad.write_text("[weights]\ntemporal = 0.3\n")  # the old per-radian weight
    with pytest.raises(RetargetConfigError, match=r"unknown key 'temporal'.*joint_speed"):
        load_config(bad)
    bad.write_text("[weights]\njoint_speed = 0\n")
    with pytest.raises(RetargetConfigError, match="joint_speed and frame_rate must be positive"):
        load_config(bad)
    bad.write_text("[solver]\nspeed_limit = -1\n")
    with pytest.raises(RetargetConfigError, match="speed_limit"):
        load_config(bad)


def test_temporal_weight_follows_the_time_step() -> None:
    w = load_config().weights
    # A step of joint_speed * dt costs 1 mm: 12 rad/s over a 30 Hz frame is 0.4 rad.
    assert w.temporal() * w.joint_speed / w.frame_rate == pytest.approx(1.0)
    assert w.temporal(0.01) == pytest.approx(1.0 / (w.joint_speed * 0.01))


def test_rate_limit_scales_with_dt(solver: SharpaIK) -> None:
    solver.reset()
    q0 = solver.solve(solver.model.tips(solver.neutral))
    far = solver.model.tips(
        np.clip(solver.model.upper * 0.9, solver.model.lower, solver.model.upper)
    )
    most = solver.config.solver.speed_limit * solver.model.velocity
    for dt in (0.002, 0.01, 1 / 30):
        q = solver.solve(far, q0, dt=dt)
        assert np.all(np.abs(q - q0) <= most * dt + 1e-9)
        assert np.abs(q - q0).max() > 0.5 * (most * dt).min()  # it does move, up to the limit
    # No dt: one nominal frame of the config (30 Hz), the same answer as saying dt = 1/30 s.
    nominal = solver.config.weights.frame_dt
    q = solver.solve(far, q0)
    assert np.all(np.abs(q - q0) <= most * nominal + 1e-9)
    assert np.array_equal(q, solver.solve(far, q0, dt=nominal))
    # A one-off solve says so, and then no rate limit holds.
    assert np.any(np.abs(solver.solve(far, q0, one_off=True) - q0) > 2 * most * nominal)
    with pytest.raises(ValueError, match="dt must be a positive"):
        solver.solve(far, q0, dt=0.0)
    with pytest.raises(ValueError, match="one_off"):
        solver.solve(far, q0, dt=nominal, one_off=True)
