"""Interval arithmetic: every result contains the exact one (checked with exact rationals)."""

from fractions import Fraction

import numpy as np
import pytest

from ccm_casadi.interval import (
    Interval,
    gamma,
    interval_matmul,
    point_matmul,
    round_down,
    round_up,
    up_sum,
)


def _random_intervals(rng, N, scale=10.0):
    a = rng.normal(0, scale, N)
    b = a + rng.exponential(scale * 0.1, N)
    return Interval(a, b)


def _members(rng, iv, count=5):
    t = rng.random((count,) + iv.lo.shape)
    return [iv.lo + s * (iv.hi - iv.lo) for s in t] + [iv.lo, iv.hi]


@pytest.mark.parametrize("op", ["add", "sub", "mul", "div"])
def test_basic_operations_contain_exact_rational_results(op):
    rng = np.random.default_rng(1)
    a, b = _random_intervals(rng, 300), _random_intervals(rng, 300)
    if op == "div":
        b = Interval(np.abs(b.lo) + 0.5, np.abs(b.lo) + 0.5 + (b.hi - b.lo))
    out = {"add": a + b, "sub": a - b, "mul": a * b, "div": a / b}[op]
    for xa, xb in zip(_members(rng, a), _members(rng, b), strict=True):
        for i in range(0, 300, 7):
            fa, fb = Fraction(float(xa[i])), Fraction(float(xb[i]))
            exact = {"add": fa + fb, "sub": fa - fb, "mul": fa * fb, "div": fa / fb}[op]
            assert Fraction(float(out.lo[i])) <= exact <= Fraction(float(out.hi[i]))


def test_rounding_is_outward_even_for_exact_looking_sums():
    # 0.1 + 0.2 is not 0.3 in binary; the exact sum of the doubles must be inside
    out = Interval.point(0.1) + Interval.point(0.2)
    exact = Fraction(0.1) + Fraction(0.2)
    assert Fraction(float(out.lo)) <= exact <= Fraction(float(out.hi))
    assert out.lo < out.hi


@pytest.mark.parametrize("name,fn", [("exp", np.exp), ("tanh", np.tanh), ("log", np.log),
                                      ("sqrt", np.sqrt)])
def test_monotone_functions_contain_the_image(name, fn):
    rng = np.random.default_rng(2)
    lo = rng.uniform(0.01, 3, 500)
    iv = Interval(lo, lo + rng.uniform(0, 1, 500))
    out = getattr(iv, name)()
    for x in _members(rng, iv):
        assert np.all(out.lo <= fn(x)) and np.all(fn(x) <= out.hi)


def test_square_is_tight_at_zero_and_reciprocal_of_zero_is_unbounded():
    iv = Interval(np.array([-1.0, 2.0]), np.array([2.0, 3.0]))
    sq = iv.sq()
    assert sq.lo[0] == 0.0 and sq.hi[0] >= 4.0 and sq.lo[1] <= 4.0
    rec = iv.reciprocal()
    assert rec.lo[0] == -np.inf and rec.hi[0] == np.inf


def test_log_and_sqrt_of_invalid_arguments_are_nan():
    iv = Interval(np.array([-1.0]), np.array([1.0]))
    assert np.isnan(iv.log().lo[0]) and np.isnan(iv.sqrt().hi[0])


def test_matrix_products_contain_every_member_product():
    rng = np.random.default_rng(3)
    P = rng.normal(size=(50, 3, 4))
    lo = rng.normal(size=(50, 4, 2))
    x = Interval(lo, lo + rng.uniform(0, 0.1, lo.shape))
    right = rng.normal(size=(50, 2, 2))
    out1, out2 = point_matmul(P, x), point_matmul(P, x, right)
    alo = rng.normal(size=(50, 3, 4))
    a = Interval(alo, alo + 0.05)
    out3 = interval_matmul(a, x)
    for X in _members(rng, x):
        assert np.all((out1.lo <= P @ X) & (P @ X <= out1.hi))
        assert np.all((out2.lo <= P @ X @ right) & (P @ X @ right <= out2.hi))
        for A in _members(rng, a, 2):
            assert np.all((out3.lo <= A @ X) & (A @ X <= out3.hi))


def test_gamma_and_up_sum_are_upper_bounds():
    assert gamma(10) > 10 * 2.0 ** -53
    terms = np.full(1000, 0.1)
    assert Fraction(float(up_sum(terms, axis=0))) >= 1000 * Fraction(0.1)


def test_directed_rounding_moves_at_least_one_ulp_and_at_most_three():
    rng = np.random.default_rng(4)
    tiny, big = np.finfo(float).smallest_subnormal, np.finfo(float).max
    v = rng.normal(size=20000) * 10.0 ** rng.integers(-320, 308, 20000)
    special = np.array([0.0, -0.0, tiny, -tiny, 3 * tiny, 2.0 ** -1022, -(2.0 ** -1022),
                        2.0 ** -1021, 1.0, -1.0, 2.0, -2.0, 1 - 2.0 ** -53, big, -big])
    v = np.concatenate([v, special])
    with np.errstate(over="ignore"):
        up, down = round_up(v), round_down(v)
        assert np.all(up >= np.nextafter(v, np.inf)) and np.all(down <= np.nextafter(v, -np.inf))
        three_up, three_down = v, v
        for _ in range(3):
            three_up, three_down = np.nextafter(three_up, np.inf), np.nextafter(three_down, -np.inf)
    assert np.all(up <= three_up) and np.all(down >= three_down)
    # exact check at a few values: the step covers the exact rounding error of a sum
    for a, b in [(0.1, 0.2), (1e16, 1.0), (-2.0 ** -1022, 2.0 ** -1074)]:
        s = np.float64(a) + np.float64(b)
        assert Fraction(float(round_down(s))) <= Fraction(a) + Fraction(b) <= Fraction(
            float(round_up(s)))
    # an overflow's bound on the far side stays infinite, on the near side it is the largest
    # double (the exact value is at least that large); NaN stays NaN
    odd = np.array([np.inf, -np.inf, np.nan])
    with np.errstate(invalid="ignore"):
        up, down = round_up(odd), round_down(odd)
    assert up[0] == np.inf and down[1] == -np.inf
    assert down[0] == big and up[1] == -big
    assert np.isnan(up[2]) and np.isnan(down[2])
    assert round_down(np.float64(np.inf)) == big and round_up(np.float64(-np.inf)) == -big
    assert round_up(np.float64(1.0)) > 1.0 and round_down(0.0) < 0.0     # scalars too


def test_lower_text_never_writes_a_figure_above_the_bound():
    from decimal import Decimal

    from ccm_casadi.interval import lower_text
    assert lower_text(0.050986) == "0.0509"          # to nearest it would be 0.0510
    assert lower_text(-0.99152) == "-0.9916"
    assert lower_text(0.26) == "0.2600" and lower_text(-127.00732) == "-127.0074"
    assert lower_text(0.19749999999999998) == "0.1974"   # just below 0.1975 as a float
    assert lower_text(float("-inf")) == "-inf" and lower_text(float("nan")) == "nan"
    assert lower_text(-0.0) == "0.0000" and lower_text(-1e30).startswith("-1000000000000000")
    rng = np.random.default_rng(0)
    for v in np.concatenate([rng.normal(size=2000), rng.normal(size=200) * 1e-5]):
        text = lower_text(v)
        assert Decimal(text) <= Decimal(float(v)) < Decimal(text) + Decimal("0.0001")


def test_upper_text_never_writes_a_figure_below_the_bound():
    from decimal import Decimal

    from ccm_casadi.interval import upper_text
    assert upper_text(0.005014) == "0.0051"          # to nearest it would be 0.0050
    assert upper_text(-0.99152) == "-0.9915" and upper_text(0.25) == "0.2500"  # exact
    assert upper_text(0.26) == "0.2601"   # the float 0.26 lies above 0.26
    assert upper_text(0.19750000000000001) == "0.1976"   # just above 0.1975 as a float
    assert upper_text(-1e-9) == "0.0000" and upper_text(-0.0) == "0.0000"
    assert upper_text(float("inf")) == "inf" and upper_text(float("nan")) == "nan"
    rng = np.random.default_rng(1)
    for v in np.concatenate([rng.normal(size=2000), rng.normal(size=200) * 1e-5]):
        text = upper_text(v)
        assert Decimal(text) - Decimal("0.0001") < Decimal(float(v)) <= Decimal(text)


def test_an_overflowed_bound_never_turns_into_a_finite_wrong_one():
    """Found by an audit: x² of x = 1e155 overflowed to [inf, inf], and 1/x² became [0, 0]."""
    def point(v):
        return Interval(np.array([v]), np.array([v]))

    with np.errstate(over="ignore", divide="ignore"):
        cases = [(point(1e155).sq().reciprocal(), Fraction(1, 10 ** 310)),
                 # found by a second audit: 2·MAX overflowed to [inf, inf] in `twice`
                 (point(1e155).sq().twice().reciprocal(), Fraction(1, 2 * 10 ** 310)),
                 (point(1e-320).reciprocal().reciprocal(), Fraction(1e-320)),
                 (point(1e200).sq().sqrt().reciprocal(), Fraction(1, 10 ** 200))]
    for out, exact in cases:
        assert Fraction(float(out.lo[0])) <= exact <= Fraction(float(out.hi[0]))
