"""checks.py: the two value rules the validators share."""

import math

import numpy as np

from trajdiffuser.checks import is_finite, is_int


def test_an_integer_in_range_is_never_a_bool_or_a_float():
    assert is_int(3) and is_int(np.int64(3), 1, 3) and is_int(0, 0) and is_int(-5)
    assert not is_int(True) and not is_int(3.0) and not is_int("3") and not is_int(None)
    assert not is_int(4, 1, 3) and not is_int(0, 1) and is_int(10**30, 1)


def test_a_finite_number_in_range():
    assert is_finite(0.5, 0, 1) and is_finite(np.float32(2)) and is_finite(3, 0) and is_finite(0.0, 0)
    assert not is_finite(0.0, 0, above=True) and is_finite(1e-300, 0, above=True)
    for bad in (math.nan, math.inf, -math.inf, True, "1", None):
        assert not is_finite(bad)
    assert not is_finite(21, 0, 20) and not is_finite(-1e-9, 0)
