"""Numbers from the command line, checked at the edge: finite and inside their range."""

from __future__ import annotations

import math


class NumberError(ValueError):
    """A number a user cannot have meant; the message is one line naming the flag."""


def check_number(
    flag: str, value: float | None, low: float, high: float, *, low_open: bool = False
) -> None:
    """Refuse nan, inf and values outside [low, high] (or (low, high] when `low_open`)."""
    if value is None:
        return
    above = value > low if low_open else value >= low
    if not (math.isfinite(value) and above and value <= high):  # nan fails every comparison
        lower = f"more than {low:g}" if low_open else f"at least {low:g}"
        raise NumberError(f"{flag} {value}: give a number {lower} and at most {high:g}")
