"""What the training studies (ablations.py, scaling.py) share: their common flags, the
--report guard and the config with the command line's overrides.

Imported as a sibling by scripts run as `python tools/bench/NAME.py` (tools/ is not a package).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from uvta.outputs import OutputError, check_output
from uvta.training.config import RunConfig, load_config


def study_parser(doc: str, report: str, holdout: int) -> argparse.ArgumentParser:
    """A parser with the flags every study takes; `report` is --report's default file."""
    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--archives", nargs="+", type=Path, required=True)
    p.add_argument("--task", default="liquid_transfer")
    p.add_argument("--config", default="tiny")
    p.add_argument("--epochs", type=int, default=6)
    p.add_argument("--lr", type=float, help="override the config's learning rate")
    p.add_argument("--batch-size", type=int, help="override the config's batch size")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument(
        "--holdout", type=int, default=holdout, help=f"held-out robot episodes ({holdout})"
    )
    p.add_argument("--camera", default="640x480", help="eval camera WxH: the archives' size")
    p.add_argument("--cache", type=Path, help="processed-episode cache")
    p.add_argument("--report", type=Path, default=Path(report), help="runs as JSON, after each run")
    p.add_argument("--force", action="store_true", help="replace an existing --report")
    return p


def study_args(p: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parse, refusing an existing --report without --force (the project's output rule)."""
    args = p.parse_args(argv)
    try:
        check_output(args.report, "--report", args.force)
    except OutputError as e:
        p.error(str(e))
    return args


def study_config(args: argparse.Namespace) -> RunConfig:
    """The named config with --lr and --batch-size applied where given."""
    return load_config(args.config).with_train(lr=args.lr, batch_size=args.batch_size)
