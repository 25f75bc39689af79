"""`uvta-eval`: closed-loop rollouts of a trained policy in the MuJoCo task, scored.

Each rollout is a randomised scene (cup position and fill; scene seeds disjoint from those of
the simulated demonstrations), the policy running as deployed (uvta.training.policy: 30 Hz,
16-step chunks of which 8 are executed, 16 DDIM steps), scored on the task's milestones
(uvta.sim.milestones) and written as a robot episode (reviewable with `uvta-review`). The
success rate is the paper's Eq. 1-2 (uvta.training.score) with a 95% interval.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import io
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from uvta import outputs
from uvta.archive.layout import episode_path
from uvta.archive.topics import CAMERA_IMAGE
from uvta.numbers import check_number
from uvta.outputs import OutputError
from uvta.sim.milestones import TASK, Score, decision, score_rollout
from uvta.sim.mujoco_controller import start_episode
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import CONTROL_HZ, Layout
from uvta.sim.robot_episodes import RobotSimOptions, session_metadata, write_log
from uvta.training.checkpoint import CheckpointError
from uvta.training.device import check_device
from uvta.training.policy import PolicyError, PolicyRunner, RunnerOptions
from uvta.training.score import success_rate

#: Evaluation scenes are Layout.sample(EVAL_SEED_BASE + seed * 10_000 + rollout): far from
#: the demonstration seeds `uvta-capture --robot` uses (seed * 100_003 + episode).
EVAL_SEED_BASE = 1_000_000_000
Z95 = 1.959963984540054


def wilson_interval(sr_percent: float, n: int, z: float = Z95) -> tuple[float, float]:
    """95% interval (percent) of a success rate over n rollouts.

    For pass/fail scores this is the Wilson score interval; a graded score in [0, 1] with mean
    p has variance at most p (1 - p), so for stage-wise scores it is conservative."""
    if n <= 0:
        raise ValueError("no rollouts")
    p = sr_percent / 100.0
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    lo = 0.0 if p <= 0.0 else max(0.0, centre - half)  # exact ends, not rounding residue
    hi = 1.0 if p >= 1.0 else min(1.0, centre + half)
    return 100.0 * lo, 100.0 * hi


@dataclass(frozen=True)
class EvalOptions:
    """How a policy is evaluated."""

    rollouts: int = 20
    seed: int = 0
    duration_s: float = 8.0
    camera_width: int = 640
    camera_height: int = 480
    execute_steps: int = 8
    device: str | None = None
    #: Layout seeds to roll out in, one rollout each, instead of the evaluation scenes (the
    #: ladder's overfitting rung replays a demonstration's own scene).
    scenes: tuple[int, ...] = ()


@dataclass(frozen=True)
class EvalResult:
    """Scores of every rollout, the success rate (percent) and its 95% interval."""

    scores: list[Score]
    episodes: list[Path]
    sr: float
    ci: tuple[float, float]


def scene_seed(seed: int, rollout: int) -> int:
    """The Layout seed of one evaluation rollout."""
    return EVAL_SEED_BASE + seed * 10_000 + rollout


def _eta(done: int, total: int, elapsed: float) -> str:
    left = elapsed / max(done, 1) * (total - done)
    return f"{int(left // 60)}m{int(left % 60):02d}s"


def evaluate(
    policy: Path,
    out: Path,
    options: EvalOptions,
    say: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
) -> EvalResult:
    """Run and score `options.rollouts` closed-loop rollouts; write each as an episode."""
    runner_options = RunnerOptions(options.execute_steps, options.seed, options.device)
    runner = PolicyRunner.load(policy, runner_options)
    robot = SimRobot(options.camera_width, options.camera_height, render=True, seed=options.seed)
    n_exec = runner.options.execute_steps
    updates = math.ceil(options.duration_s * CONTROL_HZ / n_exec)
    scores: list[Score] = []
    paths: list[Path] = []
    t0 = time.monotonic()
    seeds = options.scenes or tuple(scene_seed(options.seed, i) for i in range(options.rollouts))
    for i, layout_seed in enumerate(seeds):
        layout = Layout.sample(layout_seed)
        start_episode(robot, layout)
        runner.reset(seed=options.seed * 10_000 + i)
        for _ in range(updates):
            chunk = runner.act(robot.observe())
            robot.execute(chunk.wrist_targets[:n_exec], chunk.joint_targets[:n_exec])
        score = score_rollout(robot.log)
        scores.append(score)
        paths.append(_write(robot, out, policy, options, i, layout_seed, score))
        sr = float(success_rate([s.score for s in scores]))
        say(f"rollout {i + 1}/{len(seeds)}  cup {'full ' if layout.full else 'empty'}  "
            f"{';'.join(score.achieved) or 'none'}  SR so far {sr:.1f}  "
            f"ETA {_eta(i + 1, len(seeds), time.monotonic() - t0)}")  # fmt: skip
    sr = float(success_rate([s.score for s in scores]))
    return EvalResult(scores, paths, sr, wilson_interval(sr, len(scores)))


def scripted_ceiling(rollouts: int, seed: int, duration_s: float = 8.0) -> EvalResult:
    """The scripted demonstrator's success on the same scenes `evaluate` uses (the ceiling)."""
    from uvta.sim.mujoco_controller import run_scripted

    robot = SimRobot(render=False, seed=seed)
    scores = []
    for i in range(rollouts):
        run_scripted(robot, Layout.sample(scene_seed(seed, i)), duration_s)
        scores.append(score_rollout(robot.log))
    sr = float(success_rate([s.score for s in scores]))
    return EvalResult(scores, [], sr, wilson_interval(sr, rollouts))


def _write(
    robot: SimRobot, out: Path, policy: Path, options: EvalOptions, i: int, layout_seed: int,
    score: Score,
) -> Path:  # fmt: skip
    now = dt.datetime.now().astimezone()
    episode_id, path = episode_path(out, TASK, now)
    sim_options = RobotSimOptions(seed=layout_seed, duration_s=options.duration_s,
                                  camera_width=options.camera_width,
                                  camera_height=options.camera_height,
                                  command_noise=False)  # fmt: skip
    meta = session_metadata(sim_options, TASK, episode_id, "uvta-eval",
                            now.isoformat(timespec="milliseconds"))  # fmt: skip
    meta["uvta.rollout"] = {
        "policy": str(policy),
        "seed": str(options.seed),
        "rollout": str(i),
        "milestones": ";".join(score.achieved),
        "score": str(float(score.score)),
    }
    write_log(path, robot.log, sim_options, meta, method="policy")
    return path


def write_table(path: Path, scores: list[Score]) -> None:
    """The rollouts as a `uvta-score` table (task,rollout,milestones), written whole or not."""
    text = io.StringIO(newline="")
    w = csv.writer(text)
    w.writerow(["task", "rollout", "milestones"])
    for i, s in enumerate(scores):
        w.writerow([TASK, i, ";".join(s.achieved)])
    outputs.write_text(path, text.getvalue())


def _training_camera(policy: Path) -> tuple[int, int] | None:
    """The wrist camera size (w, h) of the first robot episode the policy was trained on."""
    import cv2
    import numpy as np

    from uvta.archive.reader import ArchiveError, open_episode

    for d in (policy, policy / "policy"):
        try:
            manifest = json.loads((d / "manifest.json").read_text())
        except (OSError, ValueError):
            continue
        for row in manifest.get("episodes", []):
            if row.get("embodiment") != "robot" or not Path(row.get("source", "")).is_file():
                continue
            try:
                for m in open_episode(Path(row["source"])).messages([CAMERA_IMAGE]):
                    img = cv2.imdecode(np.frombuffer(m.message.data, np.uint8), cv2.IMREAD_COLOR)
                    return None if img is None else (img.shape[1], img.shape[0])
            except ArchiveError:
                continue
    return None


def _check_args(args: argparse.Namespace) -> tuple[int, int]:
    """The camera size, once every number and the device are checked (one-line ValueError)."""
    try:
        width, height = (int(v) for v in args.camera.lower().split("x"))
    except ValueError:
        raise ValueError(f"--camera {args.camera!r}: expected WIDTHxHEIGHT, e.g. 640x480") from None
    check_number("--rollouts", args.rollouts, 1, 100_000)
    check_number("--seed", args.seed, 0, 100_000)
    check_number("--duration", args.duration, 0, 600, low_open=True)
    check_number("--execute-steps", args.execute_steps, 1, 16)
    if not (32 <= width <= 4096 and 32 <= height <= 4096):
        raise ValueError(f"--camera {args.camera}: give 32 to 4096 pixels each way, e.g. 640x480")
    check_device(args.device)
    if not args.policy.exists():
        raise ValueError(f"--policy {args.policy}: not a checkpoint: no such folder; give a "
                         "run's policy/ folder")  # fmt: skip
    return width, height


def _check_policy(policy: Path, width: int, height: int) -> None:
    """The policy was trained on images of the --camera size (where its episodes tell)."""
    trained = _training_camera(policy)
    if trained is not None and trained != (width, height):
        raise ValueError(f"--camera {width}x{height}: the policy was trained on "
                         f"{trained[0]}x{trained[1]} images; pass --camera "
                         f"{trained[0]}x{trained[1]}")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Entry point: evaluate a policy in simulation and print its success rate."""
    p = argparse.ArgumentParser(
        prog="uvta-eval",
        description="Closed-loop rollouts of a trained policy in the simulated liquid-transfer "
        "task (MuJoCo), each scored on the milestones contact, draw (lift), transport (the "
        "right decision for the fill) and dispense (poured into the bowl, or put back), and "
        "written as a robot episode. Prints the success rate (paper Eq. 1-2) with a 95% "
        "interval; the rollouts also go to OUT/rollouts.csv for uvta-score.",
    )
    p.add_argument("--policy", type=Path, required=True, help="policy or checkpoint folder")
    p.add_argument("--rollouts", type=int, default=20, help="number of rollouts (20)")
    p.add_argument("--seed", type=int, default=0, help="picks the scenes and sampling, >= 0 (0)")
    p.add_argument("--out", type=Path, help="where episodes go (default: POLICY/../eval/seedS)")
    p.add_argument("--duration", type=float, default=8.0, help="seconds per rollout (8)")
    p.add_argument("--camera", default="640x480",
                   help="wrist camera WxH; must be the demonstrations' size (640x480)")  # fmt: skip
    p.add_argument("--execute-steps", type=int, default=8, metavar="N",
                   help="waypoints of each 16-step plan executed before replanning; fewer "
                   "replans more often (8, the paper's)")  # fmt: skip
    p.add_argument("--device", help="torch device (default: CUDA when available, else CPU)")
    p.add_argument("--force", action="store_true",
                   help="replace an earlier rollouts.csv (never an episode)")  # fmt: skip
    args = p.parse_args(argv)
    out: Path | None = None
    try:
        width, height = _check_args(args)
        out = args.out or args.policy.resolve().parent / "eval" / f"seed{args.seed}"
        if out.exists() and not out.is_dir():
            raise OutputError(f"--out {out}: is a file; name a folder for the rollouts")
        table = outputs.check_output(out / "rollouts.csv", "--out", args.force)
        outputs.check_output(out / "summary.json", "--out", force=True)
        _check_policy(args.policy, width, height)
        options = EvalOptions(args.rollouts, args.seed, args.duration, width, height,
                              args.execute_steps, args.device)  # fmt: skip
        result = evaluate(args.policy, out, options)
        right, lifted = decision(result.scores)
        write_table(table, result.scores)
        summary = {"policy": str(args.policy), "seed": args.seed, "rollouts": args.rollouts,
                   "execute_steps": args.execute_steps,
                   "sr": result.sr, "ci95": list(result.ci),
                   "scores": [float(s.score) for s in result.scores],
                   "full": [s.full for s in result.scores],
                   "lifted": lifted, "right_branch": right}  # fmt: skip
        outputs.write_text(out / "summary.json", json.dumps(summary, indent=1))
    except (PolicyError, CheckpointError, ValueError, OSError) as e:
        print(f"uvta-eval: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        where = f"episodes in {out}" if out is not None else "nothing written"
        print(f"uvta-eval: stopped (Ctrl-C); the finished rollouts are {where}, no "
              "rollouts.csv", file=sys.stderr)  # fmt: skip
        return 130
    lo, hi = result.ci
    print(f"{TASK}  SR {result.sr:.1f}  (95% CI {lo:.1f}-{hi:.1f}, {args.rollouts} rollouts, "
          f"seed {args.seed}); {right} of the {lifted} lifted cups took their fill's branch; "
          f"episodes and rollouts.csv in {out}")  # fmt: skip
    return 0


__all__ = ["EVAL_SEED_BASE", "EvalOptions", "EvalResult", "evaluate", "main", "scene_seed",
           "wilson_interval", "write_table"]  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
