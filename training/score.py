"""`uvta-score`: the paper's stage-wise success rate from a CSV of real-robot rollouts.

Each task has milestones with absolute scores (Appendix C); a rollout scores the highest
milestone it achieved (0 if none; scores are not summed), SR_q = 100 / N * sum of the N
rollout scores of task q, and the reported mean is the unweighted mean of the task SRs,
rounded to the nearest integer (halves up).
"""

from __future__ import annotations

import argparse
import csv
import sys
import textwrap
from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path

from uvta.milestones import MILESTONES

MEANINGS = {
    "flip_page": "lift_edge: separate and lift the page edge; multiple_pages: turn several "
    "pages together; one_page: turn exactly one page",
    "screw_light_bulb": "contact: stable contact with the bulb; one_turn: one full turn; "
    "lit: multiple turns until the bulb stays lit",
    "toggle_switch": "contact: stable contact; partial: partly actuate the switch; "
    "on: push it fully on",
    "ball_classification": "grasp: grasp the ball securely; placed: place it in a container; "
    "correct_container: the right container for its material",
    "liquid_transfer": "the simulated cup task uvta-eval scores (the paper's real task uses a "
    "dropper, same keys): contact: stable contact with the cup; draw: lift it; transport: the "
    "right move for its fill; dispense: poured into the bowl (or put back when empty)",
}
COLUMNS = ("task", "rollout", "milestones")


class ScoreError(ValueError):
    """A problem with the rollout table, naming the file and line."""


def rollout_score(task: str, achieved: Iterable[str]) -> Fraction:
    """s = max({0} + scores of the achieved milestones) for one rollout of `task`."""
    table = MILESTONES[task]
    return max([Fraction(0), *(table[m] for m in achieved)])


def success_rate(scores: list[Fraction]) -> Fraction:
    """SR = 100 / N * sum of the N rollout scores of one task, in percent."""
    if not scores:
        raise ValueError("no rollouts")
    return Fraction(100, len(scores)) * sum(scores, Fraction(0))


def round_half_up(x: Fraction) -> int:
    """Nearest integer, halves rounded up (67.5 -> 68)."""
    return int((x + Fraction(1, 2)).__floor__())


def read_rollouts(path: Path) -> dict[str, list[Fraction]]:
    """Rollout scores per task from the CSV at `path` (see `uvta-score --help`)."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise ScoreError(f"{path}: cannot read: {e}") from None
    rows = csv.reader(text.splitlines())
    header = [h.strip().lower() for h in next(rows, [])]
    if tuple(header) != COLUMNS:
        raise ScoreError(f"{path}:1: header must be {','.join(COLUMNS)}, got {','.join(header)}")
    scores: dict[str, list[Fraction]] = {}
    seen: dict[tuple[str, str], int] = {}
    for line, row in enumerate(rows, start=2):
        if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
            continue
        where = f"{path}:{line}"
        if len(row) != 3:
            raise ScoreError(
                f"{where}: expected 3 columns (task,rollout,milestones), got {len(row)}"
            )
        task, rollout, field = (c.strip() for c in row)
        if task not in MILESTONES:
            raise ScoreError(f"{where}: unknown task {task!r}; known: {', '.join(MILESTONES)}")
        if not rollout:
            raise ScoreError(f"{where}: empty rollout id")
        if (task, rollout) in seen:
            raise ScoreError(
                f"{where}: rollout {rollout!r} of {task} already on line {seen[task, rollout]}"
            )
        seen[task, rollout] = line
        achieved = [m.strip() for m in field.split(";") if m.strip()]
        if achieved == ["none"]:
            achieved = []
        for m in achieved:
            if m not in MILESTONES[task]:
                raise ScoreError(
                    f"{where}: unknown milestone {m!r} for {task}; "
                    f"known: {', '.join(MILESTONES[task])} (or none)"
                )
        scores.setdefault(task, []).append(rollout_score(task, achieved))
    return scores


def report(scores: dict[str, list[Fraction]], tasks: list[str]) -> tuple[list[str], int]:
    """Printable lines (per-task SR, then the mean) and the rounded mean over `tasks`."""
    missing = [t for t in tasks if t not in scores]
    if missing:
        have = ",".join(t for t in MILESTONES if t in scores)
        raise ScoreError(f"no rollouts for {', '.join(missing)}; the mean needs every task, "
                         f"or pass --tasks {have} to average over those only")  # fmt: skip
    lines = []
    rates = []
    for task in tasks:
        sr = success_rate(scores[task])
        rates.append(sr)
        lines.append(f"{task:<20} SR {float(sr):5.1f}  ({len(scores[task])} rollouts)")
    extra = sorted(set(scores) - set(tasks))
    lines += [f"{t:<20} SR {float(success_rate(scores[t])):5.1f}  (not in the mean)" for t in extra]
    mean = sum(rates, Fraction(0)) / len(rates)
    lines.append(
        f"{'mean':<20} SR {round_half_up(mean):3d}    ({len(tasks)} tasks, {float(mean):.2f})"
    )
    return lines, round_half_up(mean)


def _epilog() -> str:
    lines = ["milestone keys per task (score: key):"]
    for task, table in MILESTONES.items():
        keys = ", ".join(f"{float(s):.1f} {k}" for k, s in table.items())
        lines.append(f"  {task}: {keys}")
        lines.append(
            textwrap.fill(MEANINGS[task], 88, initial_indent="    ", subsequent_indent="    ")
        )
    lines += [
        "",
        "example:",
        "  task,rollout,milestones",
        "  flip_page,1,lift_edge;one_page",
        "  flip_page,2,lift_edge;multiple_pages",
        "  flip_page,3,",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Entry point: print each task's stage-wise SR and the mean over the tasks."""
    p = argparse.ArgumentParser(
        prog="uvta-score",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.fill(
            "Stage-wise success rate of real-robot rollouts (the paper's Appendix C). "
            "The CSV has the header task,rollout,milestones and one line per rollout: the task "
            "key, a rollout id unique within the task, and the milestones it achieved separated "
            "by ';' (empty or 'none' for none). A rollout scores its best milestone, 0 if none; "
            "SR = 100/N * sum of scores per task; the mean over the tasks is rounded to the "
            "nearest integer. Lines starting with # are skipped.",
            88,
        ),
        epilog=_epilog(),
    )
    p.add_argument("csv", type=Path, help="rollout table (task,rollout,milestones)")
    p.add_argument(
        "--tasks",
        help="comma-separated tasks the mean is over (default: all five, or the one task of a "
        "one-task table such as uvta-eval's rollouts.csv; the paper's scaling study uses "
        "flip_page,screw_light_bulb,toggle_switch)",
    )
    args = p.parse_args(argv)
    tasks = [t.strip() for t in (args.tasks or ",".join(MILESTONES)).split(",") if t.strip()]
    unknown = [t for t in tasks if t not in MILESTONES]
    if unknown or not tasks:
        print(f"uvta-score: --tasks: unknown task {unknown[0] if unknown else '(none given)'!r}; "
              f"known: {', '.join(MILESTONES)}", file=sys.stderr)  # fmt: skip
        return 2
    try:
        scores = read_rollouts(args.csv)
        if args.tasks is None and len(scores) == 1:
            tasks = list(scores)  # one task's table: its SR is the whole answer
        lines, _ = report(scores, tasks)
    except ScoreError as e:
        print(f"uvta-score: {e}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
