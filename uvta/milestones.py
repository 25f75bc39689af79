"""The paper's milestones per task and what each is worth (its Table of scores): vocabulary that
scoring, the simulator and the review pages share, so it lives at the bottom of the house."""

from __future__ import annotations

from fractions import Fraction

# task -> milestone key -> score, in the order of the paper's table.
MILESTONES: dict[str, dict[str, Fraction]] = {
    "flip_page": {"lift_edge": Fraction("0.3"), "multiple_pages": Fraction("0.7"),
                  "one_page": Fraction(1)},
    "screw_light_bulb": {"contact": Fraction("0.2"), "one_turn": Fraction("0.5"),
                         "lit": Fraction(1)},
    "toggle_switch": {"contact": Fraction("0.2"), "partial": Fraction("0.6"),
                      "on": Fraction(1)},
    "ball_classification": {"grasp": Fraction("0.2"), "placed": Fraction("0.6"),
                            "correct_container": Fraction(1)},
    "liquid_transfer": {"contact": Fraction("0.2"), "draw": Fraction("0.5"),
                        "transport": Fraction("0.7"), "dispense": Fraction(1)},
}  # fmt: skip

__all__ = ["MILESTONES"]
