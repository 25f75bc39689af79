"""`uvta-score`: the paper's stage-wise success rate."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import pytest

from uvta.training.score import (
    MILESTONES,
    ScoreError,
    main,
    read_rollouts,
    report,
    rollout_score,
    round_half_up,
    success_rate,
)

ROOT = Path(__file__).resolve().parents[2]
TASKS = list(MILESTONES)


def test_rollout_score_is_the_best_milestone_not_the_sum() -> None:
    assert rollout_score("flip_page", ["lift_edge", "multiple_pages"]) == Fraction(7, 10)
    assert rollout_score("flip_page", ["lift_edge", "one_page"]) == 1
    assert rollout_score("flip_page", ["one_page"]) == 1
    assert rollout_score("flip_page", []) == 0
    assert rollout_score("liquid_transfer", ["contact", "draw", "transport"]) == Fraction(7, 10)
    assert rollout_score("screw_light_bulb", ["contact", "one_turn"]) == Fraction(1, 2)
    assert rollout_score("toggle_switch", ["partial"]) == Fraction(3, 5)
    assert rollout_score("ball_classification", ["grasp", "placed"]) == Fraction(3, 5)


def test_table_has_the_papers_scores() -> None:
    top = {t: max(m.values()) for t, m in MILESTONES.items()}
    assert set(top.values()) == {1} and len(MILESTONES) == 5
    assert sorted(float(s) for s in MILESTONES["liquid_transfer"].values()) == [0.2, 0.5, 0.7, 1]


def test_success_rate_and_rounding() -> None:
    scores = [Fraction(1)] * 3 + [Fraction(7, 10)] * 2 + [Fraction(3, 10)] + [Fraction(0)] * 4
    assert success_rate(scores) == 47  # 100/10 * (3 + 1.4 + 0.3)
    assert round_half_up(Fraction(135, 2)) == 68 and round_half_up(Fraction(1345, 20)) == 67
    assert round_half_up(Fraction(665, 10)) == 67  # halves go up, not to even


def _write(tmp_path: Path, lines: list[str]) -> Path:
    path = tmp_path / "rollouts.csv"
    path.write_text("\n".join(["task,rollout,milestones", *lines]) + "\n")
    return path


def test_report_five_task_mean(tmp_path: Path) -> None:
    lines = [
        "flip_page,1,lift_edge;one_page",
        "flip_page,2,lift_edge;multiple_pages",  # 0.7
        "screw_light_bulb,1,contact;one_turn;lit",
        "screw_light_bulb,2,",
        "toggle_switch,1,none",
        "toggle_switch,2,contact",
        "ball_classification,1,grasp;placed",
        "# a comment",
        "",
        "liquid_transfer,1,contact;draw;transport;dispense",
    ]
    scores = read_rollouts(_write(tmp_path, lines))
    out, mean = report(scores, TASKS)
    # SRs: 85, 50, 10, 60, 100 -> mean 61
    assert mean == 61
    assert "85.0" in out[0] and "50.0" in out[1] and "10.0" in out[2]
    assert out[-1].split()[:3] == ["mean", "SR", "61"]


def test_main_prints_and_subset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lines = ["flip_page,a,one_page", "screw_light_bulb,a,one_turn", "toggle_switch,a,partial"]
    path = _write(tmp_path, lines)
    assert main([str(path), "--tasks", "flip_page,screw_light_bulb,toggle_switch"]) == 0
    text = capsys.readouterr().out
    assert "mean" in text and " 70 " in text  # (100 + 50 + 60) / 3
    assert main([str(path)]) == 2
    err = capsys.readouterr().err
    assert "ball_classification" in err and "liquid_transfer" in err and err.count("\n") == 1


@pytest.mark.parametrize(
    ("line", "words"),
    [
        ("flip_pages,1,one_page", ["rollouts.csv:2", "unknown task 'flip_pages'"]),
        ("flip_page,1,one_pages", ["rollouts.csv:2", "unknown milestone 'one_pages'"]),
        ("toggle_switch,1,lit", ["rollouts.csv:2", "'lit'", "toggle_switch"]),
        ("flip_page,1", ["rollouts.csv:2", "3 columns"]),
        ("flip_page,,one_page", ["rollouts.csv:2", "rollout id"]),
    ],
)
def test_bad_lines_name_the_line(tmp_path: Path, line: str, words: list[str]) -> None:
    with pytest.raises(ScoreError) as e:
        read_rollouts(_write(tmp_path, [line]))
    assert "\n" not in str(e.value)
    for w in words:
        assert w in str(e.value)


def test_duplicate_rollout_and_header(tmp_path: Path) -> None:
    with pytest.raises(ScoreError, match=r"rollouts.csv:3: .*already on line 2"):
        read_rollouts(_write(tmp_path, ["flip_page,1,", "flip_page,1,one_page"]))
    bad = tmp_path / "bad.csv"
    bad.write_text("task,milestones\nflip_page,one_page\n")
    with pytest.raises(ScoreError, match=r"bad.csv:1: header"):
        read_rollouts(bad)


def test_console_script_declared() -> None:
    assert 'uvta-score = "uvta.training.score:main"' in (ROOT / "pyproject.toml").read_text()
