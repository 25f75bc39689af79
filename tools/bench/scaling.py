"""The scaling study in simulation: success rate against the share of human episodes.

    python tools/bench/scaling.py --archives DIR... [--eval 20] [--seeds 3] [--config tiny]

With the robot episodes fixed, the full UVTA policy is trained on 0, 25, 50, 75 and 100% of
the human episodes found under --archives (the first N by the training split's order,
uvta.training.train's `human_episodes`), once per seed, and each policy runs --eval
closed-loop rollouts in the MuJoCo task (uvta.sim.evaluate; the same scenes for every point).
Prints the success rate per point (mean +- std over seeds, pooled 95% interval) and the held-out
action error beside it, and writes every run to --report as JSON.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from study import study_args, study_config, study_parser

from uvta.archive.layout import find_episodes
from uvta.archive.reader import ArchiveError, open_episode
from uvta.sim.evaluate import EvalOptions, evaluate, wilson_interval
from uvta.training.train import TrainOptions, train

SHARES = (0.0, 0.25, 0.5, 0.75, 1.0)


def count_human(roots: list[Path], task: str) -> int:
    """Human episodes of `task` under the archive folders."""
    n = 0
    for path in (p for r in roots for p in find_episodes(r)):
        try:
            s = open_episode(path).session
        except ArchiveError:
            continue
        n += s.get("embodiment", "human") == "human" and s.get("task") == task
    return n


def main(argv: list[str] | None = None) -> int:
    """Train and evaluate one policy per (share, seed) and print the curve."""
    p = study_parser(__doc__, "scaling.json", holdout=2)
    p.add_argument("--eval", type=int, default=20, help="closed-loop rollouts per policy (20)")
    args = study_args(p, argv)
    width, height = (int(v) for v in args.camera.lower().split("x"))
    available = count_human(args.archives, args.task)
    if available == 0:
        print(f"scaling: no human {args.task} episodes under the archives", file=sys.stderr)
        return 2
    base = study_config(args)
    runs: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="uvta-scaling-") as tmp:
        for share in SHARES:
            n_human = round(share * available)
            for seed in range(args.seeds):
                cfg = base.with_train(seed=seed, epochs=args.epochs, checkpoint_every=args.epochs)
                t0 = time.monotonic()
                out = Path(tmp) / f"h{n_human}_{seed}"
                result = train(TrainOptions(
                    archives=args.archives, task=args.task, out=out, config=cfg,
                    human_episodes=n_human, holdout=args.holdout, split_seed=0,
                    cache_dir=args.cache,
                    log_every=10**9, say=lambda _m: None))  # fmt: skip
                assert result.policy_dir is not None and result.heldout is not None
                opts = EvalOptions(args.eval, seed, camera_width=width, camera_height=height)
                ev = evaluate(result.policy_dir, out / "eval", opts, say=lambda _m: None)
                row = {"share": share, "human_episodes": n_human, "seed": seed, "sr": ev.sr,
                       "scores": [float(s.score) for s in ev.scores],
                       "normalised_mse": result.heldout.as_dict()["normalised_mse"],
                       "minutes": (time.monotonic() - t0) / 60}  # fmt: skip
                runs.append(row)
                # written after every run: an interrupted study keeps what it measured
                args.report.write_text(json.dumps(runs, indent=1))
                print(f"{share:>5.0%} human ({n_human}) seed {seed}: SR {ev.sr:.1f}, action error "
                      f"{row['normalised_mse']:.4f} ({row['minutes']:.1f} min)",
                      file=sys.stderr, flush=True)  # fmt: skip
    print(f"\n{args.config} config, {args.epochs} epochs, lr {base.train.lr:g}, "
          f"{available} human episodes available, {args.eval} rollouts per policy")  # fmt: skip
    print(f"{'human':>8}{'episodes':>10}{'SR':>16}{'95% CI':>12}{'action error':>18}")
    for share in SHARES:
        rows = [r for r in runs if r["share"] == share]
        sr = np.array([r["sr"] for r in rows])
        pooled = [x for r in rows for x in r["scores"]]
        lo, hi = wilson_interval(100.0 * float(np.mean(pooled)), len(pooled))
        err = np.mean([r["normalised_mse"] for r in rows])
        print(f"{share:>8.0%}{rows[0]['human_episodes']:>10}"
              f"{f'{sr.mean():.1f} +- {sr.std(ddof=1) if len(sr) > 1 else 0.0:.1f}':>16}"
              f"{f'{lo:.0f}-{hi:.0f}':>12}{err:>18.4f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
