"""Table 1's ablations on simulated archives: held-out robot action error per variant.

    python tools/bench/ablations.py --archives DIR... [--seeds 3] [--epochs 6] [--config tiny]

Every variant is trained with `uvta-train`'s own loop (uvta.training.train) on the same archives
and the same held-out robot episodes, once per seed, and scored on those episodes by sampling
action chunks with the EMA weights (uvta.training.evaluate). Prints mean +- std over seeds of the
normalised action error (all 31 dims), the wrist translation error (mm) and the joint error
(rad), the action error again with the observations shuffled between held-out frames (a
policy that uses its inputs gets worse; one that ignores them does not), and writes every
run's numbers to --report as JSON. With `--eval N` every trained policy also runs N closed-loop
rollouts in the MuJoCo task (uvta.sim.evaluate, the same scenes for every variant and seed)
and the table gains its success rate (mean +- std over seeds, and the 95% interval of all
its rollouts pooled), with the scripted demonstrator's rate on those scenes as the ceiling.
The numbers are what they are: the task is not tuned to order them.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from study import study_args, study_config, study_parser

from uvta.sim.evaluate import (
    EvalOptions,
    evaluate,
    scripted_ceiling,
    wilson_interval,
    write_table,
)
from uvta.training.train import ABLATIONS, TrainOptions, train

_ORDER = (
    "full",
    "no_tactile_prediction",
    "vision_only",
    "with_proprio",
    "human_only",
    "robot_only",
)


def main(argv: list[str] | None = None) -> int:
    """Train every variant for every seed and print the table."""
    p = study_parser(__doc__, "ablations.json", holdout=6)
    p.add_argument(
        "--first-seed", type=int, default=0, help="seeds run are first..first+seeds-1 (0)"
    )
    p.add_argument("--variants", default=",".join(_ORDER), help="comma-separated ablations")
    p.add_argument(
        "--single-seed",
        default="human_only,robot_only",
        help="variants run with the first seed only",
    )
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--eval-frames", type=int, default=512)
    p.add_argument("--eval", type=int, default=0, help="closed-loop rollouts per policy (0)")
    p.add_argument(
        "--eval-out",
        type=Path,
        help="keep each policy's rollout episodes and rollouts.csv (for uvta-score) here",
    )
    args = study_args(p, argv)
    width, height = (int(v) for v in args.camera.lower().split("x"))
    if args.threads:
        torch.set_num_threads(args.threads)
    base = study_config(args)
    variants = [v for v in args.variants.split(",") if v]
    unknown = [v for v in variants if v not in ABLATIONS]
    if unknown:
        p.error(f"unknown variant {unknown[0]}; choose from {', '.join(ABLATIONS)}")
    single = set(args.single_seed.split(","))
    runs: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="uvta-ablations-") as tmp:
        for v in variants:
            for seed in range(
                args.first_seed, args.first_seed + (1 if v in single else args.seeds)
            ):
                cfg = base.with_train(seed=seed, epochs=args.epochs, checkpoint_every=args.epochs)
                t0 = time.monotonic()
                result = train(
                    TrainOptions(
                        archives=args.archives,
                        task=args.task,
                        out=Path(tmp) / f"{v}_{seed}",
                        config=cfg,
                        ablation=v,
                        holdout=args.holdout,
                        split_seed=0,
                        cache_dir=args.cache,
                        eval_frames=args.eval_frames,
                        log_every=10**9,
                        say=lambda _m: None,
                    )
                )
                assert result.heldout is not None
                row = {
                    "variant": v,
                    "seed": seed,
                    **result.heldout.as_dict(),
                    "final_loss": result.last_loss["loss"],
                    "minutes": (time.monotonic() - t0) / 60,
                }
                if args.eval:
                    where = (args.eval_out or Path(tmp)) / f"{v}_{seed}_eval"
                    opts = EvalOptions(args.eval, seed, camera_width=width, camera_height=height)
                    ev = evaluate(result.policy_dir, where, opts, say=lambda _m: None)
                    write_table(where / "rollouts.csv", ev.scores)  # as uvta-eval: for uvta-score
                    row |= {"sr": ev.sr, "ci95": list(ev.ci),
                            "scores": [float(s.score) for s in ev.scores]}  # fmt: skip
                runs.append(row)
                # written after every run: an interrupted sweep keeps what it measured
                args.report.write_text(json.dumps(runs, indent=1))
                print(
                    f"{v:<24} seed {seed}: action error {row['normalised_mse']:.4f}, wrist "
                    f"{row['wrist_mm']:.1f} mm, joints {row['joints_rad']:.4f} rad "
                    f"({row['minutes']:.1f} min; {row['shuffled_mse']:.4f} with inputs shuffled)"
                    + (f", SR {row['sr']:.1f}" if args.eval else ""),
                    file=sys.stderr,
                    flush=True,
                )
    ceiling = None
    if args.eval:
        seeds = sorted({r["seed"] for r in runs})
        ceiling = [scripted_ceiling(args.eval, s) for s in seeds]
        runs.append({"variant": "scripted_demonstrator", "seeds": seeds,
                     "sr": [c.sr for c in ceiling]})  # fmt: skip
    args.report.write_text(json.dumps(runs, indent=1))
    print(
        f"\n{args.config} config, {args.epochs} epochs, lr {base.train.lr:g}, batch "
        f"{base.train.batch_size}, {args.holdout} held-out robot episodes"
    )
    print(
        f"{'variant':<24}{'seeds':>6}{'action error (norm.)':>24}{'wrist mm':>18}"
        f"{'joints rad':>20}{'inputs shuffled':>24}"
        + (f"{'SR':>16}{'95% CI':>14}" if args.eval else "")
    )
    for v in variants:
        rows = [r for r in runs if r["variant"] == v]

        def ms(key: str, digits: int, rows: list[dict] = rows) -> str:
            x = np.array([r[key] for r in rows])
            return f"{x.mean():.{digits}f} +- {x.std(ddof=1) if len(x) > 1 else 0.0:.{digits}f}"

        sr = ""
        if args.eval:
            pooled = [x for r in rows for x in r["scores"]]
            lo, hi = wilson_interval(100.0 * float(np.mean(pooled)), len(pooled))
            sr = f"{ms('sr', 1):>16}{f'{lo:.0f}-{hi:.0f}':>14}"
        print(
            f"{v:<24}{len(rows):>6}{ms('normalised_mse', 4):>24}{ms('wrist_mm', 1):>18}"
            f"{ms('joints_rad', 4):>20}{ms('shuffled_mse', 4):>24}{sr}"
        )
    if ceiling:
        srs = np.array([c.sr for c in ceiling])
        sd = srs.std(ddof=1) if len(srs) > 1 else 0.0
        print(f"{'scripted demonstrator':<24}{len(srs):>6}{'':>86}"
              f"{f'{srs.mean():.1f} +- {sd:.1f}':>16}   (ceiling, same scenes)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
