"""The ladder: from the task's ceiling down to a trained policy, one link at a time.

    python tools/bench/ladder.py --robot DIR [--human DIR] [--rungs 0,1,2,3,4] [--seeds 3]
                                 [--rollouts 20] [--config cpu] [--report ladder.json]

Each rung isolates one link of archive -> policy -> robot, so a policy that fails says where:

0. the scripted expert on the evaluation scenes (the ceiling) and an open-loop replay of the
   nearest demonstration by start pose (uvta.sim.open_loop: the floor; a task where it
   scores well needs no perception);
1. a privileged-state policy (uvta.training.privileged: where the cup began and the bowl is,
   in the wrist frame, and the wrist's orientation; touch; no image), `--config` with the image
   encoder swapped for an MLP over that state (`--state-steps`): if it fails, the fault is in
   diffusion, anchoring or execution, not perception;
2. one demonstration overfitted (`--overfit-steps`), rolled out in its own scene: if it
   cannot redo what it saw, the fault is in diffusion, anchoring or execution;
3. `--config` on the robot episodes only, every `--variants` (full, vision_only, ...);
4. the same co-trained with the human episodes of `--human`.

Every policy is trained by `uvta-train`'s own loop and scored by `uvta-eval`'s (the same
unseen scenes for every rung, disjoint from the demonstrations'); the report gains each run
as it ends. The decision column is the share of rollouts that lifted the cup and then took
the right branch (pour a full cup, put an empty one back): touch-blind, it is a guess.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from uvta.archive.layout import find_episodes
from uvta.archive.reader import open_episode
from uvta.sim.evaluate import EvalOptions, EvalResult, evaluate, scene_seed, wilson_interval
from uvta.sim.milestones import Score, decision, score_rollout
from uvta.sim.mujoco_controller import run_scripted
from uvta.sim.mujoco_robot import SimRobot
from uvta.sim.mujoco_task import Layout
from uvta.sim.open_loop import nearest_demonstration, read_demonstration, replay
from uvta.training.config import RunConfig, load_config
from uvta.training.score import success_rate
from uvta.training.train import ABLATIONS, TrainOptions, train


def _row(rung: str, name: str, scores: list[Score], **extra: object) -> dict:
    sr = float(success_rate([s.score for s in scores]))
    n_right, lifted = decision(scores)
    right = 100.0 * n_right / lifted if lifted else None
    return {"rung": rung, "name": name, "sr": sr, "ci95": list(wilson_interval(sr, len(scores))),
            "decision": right, "lifted": lifted, "rollouts": len(scores),
            "scores": [float(s.score) for s in scores], **extra}  # fmt: skip


def rung0(robot_dir: Path, rollouts: int) -> list[dict]:
    """The scripted ceiling and the open-loop floor on the evaluation scenes of seed 0."""
    demos = [read_demonstration(p) for p in find_episodes(robot_dir)]
    robot = SimRobot(render=False)
    expert: list[Score] = []
    blind: list[Score] = []
    for i in range(rollouts):
        layout = Layout.sample(scene_seed(0, i))
        run_scripted(robot, layout)
        expert.append(score_rollout(robot.log))
        replay(robot, layout, nearest_demonstration(layout, demos))
        blind.append(score_rollout(robot.log))
    return [_row("0", "scripted expert", expert),
            _row("0", f"open-loop replay of the nearest of {len(demos)}", blind)]  # fmt: skip


def _train_and_eval(
    name: str, rung: str, archives: list[Path], config: RunConfig, seed: int, ablation: str,
    args: argparse.Namespace, eval_options: EvalOptions, holdout: int | None = None,
) -> dict:  # fmt: skip
    out = args.out / f"rung{rung}_{name}_seed{seed}"
    t0 = time.monotonic()
    result = train(TrainOptions(archives=archives, task=args.task, out=out,
                                config=config.with_train(seed=seed), ablation=ablation,
                                holdout=holdout, split_seed=0, cache_dir=args.cache,
                                log_every=50))  # fmt: skip
    minutes = (time.monotonic() - t0) / 60
    assert result.policy_dir is not None
    ev: EvalResult = evaluate(result.policy_dir, out / "eval", eval_options)
    held = result.heldout.as_dict() if result.heldout else {}
    return _row(rung, name, ev.scores, seed=seed, train_minutes=minutes, steps=result.steps,
                heldout=held)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    """Run the asked-for rungs and print one line per run and a table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robot", type=Path, required=True,
                   help="robot demonstrations (uvta-capture --sim --robot)")  # fmt: skip
    p.add_argument("--human", type=Path, help="human episodes for rung 4")
    p.add_argument("--rungs", default="0,1,2,3,4", help="comma-separated rungs (0,1,2,3,4)")
    p.add_argument("--task", default="liquid_transfer")
    p.add_argument("--config", default="cpu", help="config of rungs 2-4 (cpu)")
    p.add_argument("--variants", default="full,vision_only", help="ablations of rungs 3 and 4")
    p.add_argument("--seeds", type=int, default=3, help="training seeds per variant (3)")
    p.add_argument("--rollouts", type=int, default=20, help="rollouts per policy (20)")
    p.add_argument("--overfit-steps", type=int, default=600, help="rung 2's steps (600)")
    p.add_argument("--state-steps", type=int, default=12000, help="rung 1's steps (12000)")
    p.add_argument("--out", type=Path, default=Path("ladder"), help="runs and rollouts (ladder/)")
    p.add_argument("--cache", type=Path, help="processed-episode cache")
    p.add_argument("--report", type=Path, default=Path("ladder.json"), help="runs as JSON")
    p.add_argument("--force", action="store_true", help="replace an existing --report")
    args = p.parse_args(argv)
    rungs = {r.strip() for r in args.rungs.split(",") if r.strip()}
    if rungs - {"0", "1", "2", "3", "4"}:
        p.error(f"--rungs {args.rungs}: choose from 0, 1, 2, 3, 4")
    if "4" in rungs and args.human is None:
        p.error("rung 4 co-trains with human episodes: give --human DIR")
    variants = [v for v in args.variants.split(",") if v]
    if [v for v in variants if v not in ABLATIONS]:
        p.error(f"--variants {args.variants}: choose from {', '.join(ABLATIONS)}")
    if args.report.exists() and not args.force:
        p.error(f"{args.report} exists; give another --report or --force to replace it")
    if not find_episodes(args.robot):
        p.error(f"--robot {args.robot}: no episodes there")
    config = load_config(args.config)
    runs: list[dict] = []

    def keep(row: dict) -> None:
        runs.append(row)
        args.report.write_text(json.dumps(runs, indent=1))  # after every run
        d = "-" if row["decision"] is None else f"{row['decision']:.0f}%"
        print(f"rung {row['rung']} {row['name']:<44} SR {row['sr']:5.1f}  decision {d} "
              f"of {row['lifted']} lifted" + (f"  seed {row['seed']}, trained "
              f"{row['train_minutes']:.1f} min" if "seed" in row else ""),
              file=sys.stderr, flush=True)  # fmt: skip

    evals = EvalOptions(rollouts=args.rollouts)
    if "0" in rungs:
        for row in rung0(args.robot, args.rollouts):
            keep(row)
    if "1" in rungs:
        model = dataclasses.replace(config.model, vision_encoder="state", shift_pixels=0)
        cfg = dataclasses.replace(config, model=model).with_train(steps=args.state_steps)
        for seed in range(args.seeds):
            keep(_train_and_eval("privileged_state", "1", [args.robot], cfg, seed, "full", args,
                                 evals))  # fmt: skip
    if "2" in rungs:
        first = sorted(find_episodes(args.robot))[0]
        seed = int(json.loads(open_episode(first).session["rig"])["seed"])
        own = EvalOptions(rollouts=3, scenes=(seed, seed, seed))  # its own scene, 3 samplings
        cfg = config.with_train(steps=args.overfit_steps)
        keep(_train_and_eval("overfit_one", "2", [first], cfg, 0, "full", args, own, 0))
    for rung, archives in (("3", [args.robot]), ("4", [args.robot, args.human])):
        if rung not in rungs:
            continue
        for v in variants:
            for seed in range(args.seeds):
                keep(_train_and_eval(v, rung, archives, config, seed, v, args, evals))
    print(f"\n{'rung':<6}{'run':<46}{'runs':>5}{'SR':>14}{'pooled 95% CI':>16}{'decision':>10}")
    for key in dict.fromkeys((r["rung"], r["name"]) for r in runs):
        rows = [r for r in runs if (r["rung"], r["name"]) == key]
        srs = np.array([r["sr"] for r in rows])
        pooled = [x for r in rows for x in r["scores"]]
        lo, hi = wilson_interval(100.0 * float(np.mean(pooled)), len(pooled))
        right = [r["decision"] for r in rows if r["decision"] is not None]
        d = f"{np.mean(right):.0f}%" if right else "-"
        sd = srs.std(ddof=1) if len(srs) > 1 else 0.0
        print(f"{key[0]:<6}{key[1]:<46}{len(rows):>5}{f'{srs.mean():.1f} +- {sd:.1f}':>14}"
              f"{f'{lo:.0f}-{hi:.0f}':>16}{d:>10}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
