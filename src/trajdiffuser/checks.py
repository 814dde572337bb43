"""The two value rules every validator uses, in one place: an integer (Python's or numpy's, never
a bool) in a range, and a finite real number in a range. Each caller words its own message (the
field's name, its error class); this module imports nothing heavy, so light modules use it."""

from __future__ import annotations

import math
import numbers


def is_int(value, low: int | None = None, high: int | None = None) -> bool:
    """value is an integer (not a bool) with low <= value <= high (a bound None: open)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        return False
    return (low is None or value >= low) and (high is None or value <= high)


def is_finite(value, low: float | None = None, high: float | None = None, *, above: bool = False) -> bool:
    """value is a finite real number (not a bool) with low <= value <= high (`above`: value > low)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        return False
    if low is not None and (value <= low if above else value < low):
        return False
    return high is None or value <= high
