"""Retargeting benchmark: our Gauss-Newton IK against ipopt on the same problem.

    python tools/bench/ik.py [--seconds 60] [--random 300] [--sqpmethod] [--vendor-urdf PATH]
                             [--clip PATH] [--no-dex] [--clip-only]

Three target sets: `trajectory`, the robot's own fingertips along the scripted 30 Hz
demonstration (reachable, warm-started frame to frame); `random`, the fingertips of random
joint vectors, each solved cold from the neutral posture (reachable); `human`, exoskeleton
FK of the same demonstration in the palm frame, as poses (a larger hand: partly out of
reach). For each solver: ms per frame p50/p95/p99/max, frames per CPU-second, iterations,
failures (the first method did not converge) and fallbacks, fingertip and thumb-to-finger
vector errors, coupling residuals and joint-limit violations, then the ipopt/ours ratios.
Targets: p50 <= 0.25 ms, p99 <= 1 ms, >= 2000 frames/s per core offline.

Then the real clip (`hand_motion/mediapipe_video_tips.npz` of the shared data beside the
repository, or --clip): a real hand's fingertips at 30 Hz, both conversions, warm-started as
online (fallbacks in the background), against dex-retargeting's position retargeting (its
defaults, with and without its output low-pass filter) when that is importable: fingertip
error mean/p95, ms per frame p50/p99/max (wall) and p50/p99 of thread CPU time (what they
are when other processes do not take the cores), Gauss-Newton failures, frames past a joint
limit, frames with a joint step > 0.3 and > 0.5 rad (and > 0.5 rad where no target moved
5 mm), and the share of fingertip targets beyond the robot finger's reach.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from uvta.ik import SharpaIK
from uvta.ik.exo_fk import load_exo
from uvta.ik.hand import DEFAULT_URDF, PREFIX, TIP_LINKS
from uvta.sim.scene import Scene

CLIP = (
    Path(__file__).resolve().parents[2].parent
    / "shared" / "data" / "hand_motion" / "mediapipe_video_tips.npz"
)  # fmt: skip
CLIP_SETS = ("tips_uniform", "tips_per_finger")


def target_sets(ik: SharpaIK, seconds: float, n_random: int) -> dict[str, tuple[np.ndarray, bool]]:
    """name -> (targets, cold start per frame)."""
    scene = Scene()
    times = np.arange(0.0, seconds, 1.0 / 30.0)
    q = np.array([np.clip(scene.joints(t), ik.model.lower, ik.model.upper) for t in times])
    rng = np.random.default_rng(0)
    q_rand = rng.uniform(ik.model.lower, ik.model.upper, (n_random, len(ik.joint_names)))
    exo = load_exo()
    human = exo.fingertip_poses(np.array([scene.joints(t) for t in times]))
    return {
        "trajectory": (ik.model.tips(q), False),
        "random": (ik.model.tips(q_rand), True),
        "human": (human, False),
    }


def run(ik: SharpaIK, targets: np.ndarray, cold: bool) -> dict[str, float]:
    """Solve every frame in order; timings and errors."""
    ik.reset()
    n = len(targets)
    ms = np.empty(n)
    iters = np.empty(n)
    ok = np.empty(n, dtype=bool)
    fallback = np.empty(n, dtype=bool)
    tip = np.empty((n, 5))
    vec = np.empty((n, 4))
    coupling = []
    sol = np.empty((n, len(ik.joint_names)))
    cpu0 = time.process_time()
    for k in range(n):
        t0 = time.perf_counter()
        if cold:
            ik.reset()
        sol[k] = ik.solve(targets[k])
        ms[k] = (time.perf_counter() - t0) * 1e3
        s = ik.status
        iters[k], ok[k], fallback[k] = s.iterations, s.success and not s.fallback, s.fallback
        tip[k], vec[k] = s.tip_error, s.vector_error
        coupling.append(s.coupling)
    cpu = time.process_time() - cpu0
    over = np.maximum(sol - ik.model.upper, ik.model.lower - sol).max()
    return {
        "p50": np.median(ms),
        "p95": np.percentile(ms, 95),
        "p99": np.percentile(ms, 99),
        "max": ms.max(),
        "fps_cpu": n / cpu,
        "iter": iters.mean(),
        "iter_max": iters.max(),
        "fail": 1.0 - ok.mean(),
        "fallback": fallback.mean(),
        "tip_mean": tip.mean() * 1e3,
        "tip_p95": np.percentile(tip, 95) * 1e3,
        "tip_max": tip.max() * 1e3,
        "vec_mean": vec.mean() * 1e3,
        "vec_p95": np.percentile(vec, 95) * 1e3,
        "coupling_rms": float(np.sqrt(np.mean(np.square(coupling)))) if coupling[0].size else 0.0,
        "limit_excess": max(float(over), 0.0),
    }


HEADER = (
    f"{'set':<17}{'solver':<10}{'p50':>7}{'p95':>7}{'p99':>7}{'max':>8}{'fr/cpu-s':>10}"
    f"{'iter':>6}{'imax':>5}{'fail%':>7}{'fb%':>6}{'tip mean/p95/max mm':>22}"
    f"{'vec mean/p95':>14}{'coupl':>7}{'limit':>7}"
)


def line(name: str, solver: str, r: dict[str, float]) -> str:
    """One table row."""
    return (
        f"{name:<17}{solver:<10}{r['p50']:7.3f}{r['p95']:7.3f}{r['p99']:7.3f}{r['max']:8.2f}"
        f"{r['fps_cpu']:10.0f}{r['iter']:6.2f}{r['iter_max']:5.0f}{100 * r['fail']:7.2f}"
        f"{100 * r['fallback']:6.2f}"
        f"{r['tip_mean']:8.3f}/{r['tip_p95']:.3f}/{r['tip_max']:.2f}".rjust(22)
        + f"{r['vec_mean']:.3f}/{r['vec_p95']:.3f}".rjust(14)
        + f"{r['coupling_rms']:7.3f}{r['limit_excess']:7.0e}"
    )


def clip_metrics(
    q: np.ndarray, tips: np.ndarray, ms: np.ndarray, cpu_ms: np.ndarray, ik: SharpaIK
) -> dict:
    """Smoothness, accuracy and timing (wall and thread CPU ms per frame) of one solution
    sequence q (N, 22) for tips (N, 5, 3)."""
    err = np.linalg.norm(ik.model.tips(q) - tips, axis=-1) * 1e3
    step = np.abs(np.diff(q, axis=0)).max(axis=1)
    still = np.linalg.norm(np.diff(tips, axis=0), axis=-1).max(axis=1) < 0.005
    past = (q < ik.model.lower - 1e-6) | (q > ik.model.upper + 1e-6)
    return {
        "tip_mean": err.mean(),
        "tip_p95": np.percentile(err, 95),
        "p50": np.median(ms),
        "p99": np.percentile(ms, 99),
        "max": ms.max(),
        "cpu_p50": np.median(cpu_ms),
        "cpu_p99": np.percentile(cpu_ms, 99),
        "past_limit": int(np.any(past, axis=1).sum()),
        "step03": int((step > 0.3).sum()),
        "step05": int((step > 0.5).sum()),
        "step05_still": int(((step > 0.5) & still).sum()),
    }


def run_clip_ours(ik: SharpaIK, tips: np.ndarray) -> tuple[dict, float]:
    """Our IK warm-started along the clip as online (fallbacks in the background); metrics
    and the share of targets out of reach."""
    ik.background_fallback = True
    ik.reset()
    q, out = np.empty((len(tips), 22)), np.empty((len(tips), 5))
    ms, cpu = np.empty(len(tips)), np.empty(len(tips))
    failures = ik.counters.failures
    for k, frame in enumerate(tips):
        t0, c0 = time.perf_counter(), time.thread_time()
        q[k] = ik.solve(frame, dt=1.0 / 30.0)  # the clip's frame rate
        ms[k], cpu[k] = (time.perf_counter() - t0) * 1e3, (time.thread_time() - c0) * 1e3
        out[k] = ik.status.out_of_reach
    ik.background_fallback = False
    r = clip_metrics(q, tips, ms, cpu, ik)
    r["failures"] = ik.counters.failures - failures
    return r, float((out > 0.0).mean())


def dex_retargeting(urdf: Path, low_pass: bool) -> object | None:
    """dex-retargeting's position retargeting of the fingertips, if importable: its defaults,
    with or without its output low-pass filter (alpha 0.1 by default)."""
    try:
        from dex_retargeting.retargeting_config import RetargetingConfig
    except ImportError:
        return None
    cfg = RetargetingConfig(
        type="position",
        urdf_path=str(urdf),
        target_link_names=[PREFIX + t for t in TIP_LINKS],
        target_link_human_indices=np.arange(5),
        **({} if low_pass else {"low_pass_alpha": -1.0}),
    )
    return cfg.build()


def run_clip_dex(dex: object, ik: SharpaIK, tips: np.ndarray) -> dict:
    """dex-retargeting along the clip, its joints put in our order."""
    dex.reset()  # type: ignore[attr-defined]
    names = list(dex.joint_names)  # type: ignore[attr-defined]
    order = [names.index(n) for n in ik.model.file_joint_names]
    q, ms, cpu = np.empty((len(tips), 22)), np.empty(len(tips)), np.empty(len(tips))
    for k, frame in enumerate(tips):
        t0, c0 = time.perf_counter(), time.thread_time()
        qd = dex.retarget(frame)  # type: ignore[attr-defined]
        ms[k], cpu[k] = (time.perf_counter() - t0) * 1e3, (time.thread_time() - c0) * 1e3
        q[k] = np.asarray(qd)[order]
    return clip_metrics(q, tips, ms, cpu, ik)


CLIP_HEADER = (
    f"{'set':<17}{'solver':<9}{'tip mean/p95 mm':>16}{'p50':>7}{'p99':>8}{'max':>8}"
    f"{'cpu p50/p99':>13}{'fails':>6}{'>limit':>7}{'>0.3':>6}{'>0.5':>6}{'>0.5 still':>11}"
    f"{'beyond reach':>13}"
)


def clip_line(name: str, solver: str, r: dict, beyond: float | None) -> str:
    """One row of the clip table."""
    reach = "" if beyond is None else f"{100 * beyond:12.1f}%"
    return (
        f"{name:<17}{solver:<9}"
        + f"{r['tip_mean']:.2f}/{r['tip_p95']:.2f}".rjust(16)
        + f"{r['p50']:7.3f}{r['p99']:8.3f}{r['max']:8.1f}"
        + f"{r['cpu_p50']:.3f}/{r['cpu_p99']:.3f}".rjust(13)
        + (f"{r['failures']:6d}" if "failures" in r else f"{'':6}")
        + f"{r['past_limit']:7d}"
        f"{r['step03']:6d}{r['step05']:6d}{r['step05_still']:11d}{reach}"
    )


def bench_clip(ik: SharpaIK, path: Path, use_dex: bool, urdf: Path) -> None:
    """The real-clip table: ours (and dex-retargeting) on both conversions."""
    data = np.load(path)
    dex = {}
    if use_dex and dex_retargeting(urdf, True) is not None:
        dex = {"dex": dex_retargeting(urdf, True), "dex-nolp": dex_retargeting(urdf, False)}
    print(f"\nreal clip {path.name}: {len(data[CLIP_SETS[0]])} frames at 30 Hz")
    if use_dex and not dex:
        print("  (dex-retargeting is not importable: ours only)")
    print(CLIP_HEADER)
    for name in CLIP_SETS:
        tips = np.asarray(data[name], dtype=np.float64)
        r, beyond = run_clip_ours(ik, tips)
        print(clip_line(name, "ours", r, beyond))
        for label, solver in dex.items():
            print(clip_line(name, label, run_clip_dex(solver, ik, tips), None))


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and print the table and the ratios."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="demonstration length (30 Hz)")
    ap.add_argument("--random", type=int, default=300, help="number of random joint vectors")
    ap.add_argument("--sqpmethod", action="store_true", help="also CasADi's nlpsol sqpmethod")
    ap.add_argument("--vendor-urdf", help="hand URDF to use instead of the project's")
    ap.add_argument("--clip", type=Path, default=CLIP, help="real fingertip clip (.npz)")
    ap.add_argument("--no-dex", action="store_true", help="skip dex-retargeting on the clip")
    ap.add_argument("--clip-only", action="store_true", help="only the real-clip table")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    ours = SharpaIK(args.vendor_urdf)
    print(f"built in {time.perf_counter() - t0:.2f} s, compiled step: {ours.compiled}")
    urdf = Path(args.vendor_urdf) if args.vendor_urdf else DEFAULT_URDF
    if args.clip_only:
        if not args.clip.exists():
            ap.error(f"no real clip at {args.clip}; give --clip PATH")
        bench_clip(ours, args.clip, not args.no_dex, urdf)
        return
    solvers = {"gn": ours, "ipopt": SharpaIK(args.vendor_urdf, method="ipopt")}
    if args.sqpmethod:
        solvers["sqpmethod"] = SharpaIK(args.vendor_urdf, method="sqpmethod")
    sets = target_sets(ours, args.seconds, args.random)
    print("ms per frame; errors in mm; coupling RMS in rad; limit: worst excess in rad")
    print(HEADER)
    results: dict[tuple[str, str], dict[str, float]] = {}
    for name, (targets, cold) in sets.items():
        for solver, ik in solvers.items():
            results[name, solver] = r = run(ik, targets, cold)
            print(line(f"{name}({len(targets)})", solver, r))
    print("\nratios ipopt / gn (time per frame p50, p95; frames per CPU-second gn / ipopt)")
    for name in sets:
        a, b = results[name, "gn"], results[name, "ipopt"]
        print(
            f"  {name:<11} p50 x{b['p50'] / a['p50']:.1f}  p95 x{b['p95'] / a['p95']:.1f}  "
            f"throughput x{a['fps_cpu'] / b['fps_cpu']:.1f}"
        )
    traj = results["trajectory", "gn"]
    print(
        f"\ntargets (trajectory, gn): p50 {traj['p50']:.3f} <= 0.25 ms "
        f"{'ok' if traj['p50'] <= 0.25 else 'MISSED'}; p99 {traj['p99']:.3f} <= 1 ms "
        f"{'ok' if traj['p99'] <= 1.0 else 'MISSED'}; {traj['fps_cpu']:.0f} >= 2000 frames/s "
        f"{'ok' if traj['fps_cpu'] >= 2000 else 'MISSED'}"
    )
    if args.clip.exists():
        bench_clip(ours, args.clip, not args.no_dex, urdf)
    else:
        print(f"\nno real clip at {args.clip}: skipped (give --clip PATH)")


if __name__ == "__main__":
    main()
