"""Tests of ccm_casadi.values: what a setting accepts as a number."""

import numpy as np
import pytest

from ccm_casadi.values import is_integer, is_integral, is_real


@pytest.mark.parametrize("v, real, integer, integral", [
    (3, True, True, True),
    (np.int64(3), True, True, True),
    (3.0, True, False, True),
    (np.float32(2.5), True, False, False),
    (-0.0, True, False, True),
    (True, False, False, False),
    (np.bool_(False), False, False, False),
    (float("nan"), False, False, False),
    (float("inf"), False, False, False),
    ("3", False, False, False),
    (None, False, False, False),
    ([3], False, False, False)])
def test_bools_strings_and_non_finite_values_are_not_numbers(v, real, integer, integral):
    assert (is_real(v), is_integer(v), is_integral(v)) == (real, integer, integral)
