"""Affine forms: the hull of every result contains the function at sampled noise values."""

from fractions import Fraction

import numpy as np
import pytest

from ccm_casadi.affine import Affine
from ccm_casadi.interval import Interval


def _forms(rng, N=400, k=3, lo=-2.0, hi=2.0, width=0.5):
    c = rng.uniform(lo, hi, N)
    G = rng.uniform(-width, width, (N, k)) / k
    e = rng.uniform(0, width / 10, N)
    return Affine(c, G, e)


def _sample(rng, a: Affine, eps):
    eta = rng.uniform(-1, 1, a.c.shape)
    return a.c + np.sum(a.G * eps, axis=-1) + a.e * eta


def _check(rng, make, fn, count=40, **kw):
    a, b = _forms(rng, **kw), _forms(rng, **kw)
    out = make(a, b)
    hull = out.interval()
    for _ in range(count):
        eps = rng.uniform(-1, 1, a.G.shape)
        corner = rng.random(eps.shape) < 0.3
        eps[corner] = np.sign(eps[corner] + 1e-9)
        # the result is a function of the same noise values: check the correlated value
        va, vb = _sample(rng, a, eps), _sample(rng, b, eps)
        v = fn(va, vb)
        assert np.all((hull.lo <= v) & (v <= hull.hi)), fn


@pytest.mark.parametrize("name", ["add", "sub", "mul", "sq", "twice", "neg"])
def test_polynomial_operations_contain_sampled_values(name):
    rng = np.random.default_rng(0)
    make = {"add": lambda a, b: a + b, "sub": lambda a, b: a - b, "mul": lambda a, b: a * b,
            "sq": lambda a, b: a.sq(), "twice": lambda a, b: a.twice(),
            "neg": lambda a, b: -a}[name]
    fn = {"add": np.add, "sub": np.subtract, "mul": np.multiply,
          "sq": lambda a, b: a * a, "twice": lambda a, b: 2 * a, "neg": lambda a, b: -a}[name]
    _check(rng, make, fn)


@pytest.mark.parametrize("name,fn,lo,hi", [("tanh", np.tanh, -3, 3), ("exp", np.exp, -3, 3),
                                           ("log", np.log, 1, 5), ("sqrt", np.sqrt, 1, 5),
                                           ("reciprocal", lambda v: 1 / v, 1, 5)])
def test_nonlinear_functions_contain_sampled_values(name, fn, lo, hi):
    rng = np.random.default_rng(1)
    _check(rng, lambda a, b: getattr(a, name)(), lambda a, b: fn(a), lo=lo, hi=hi)


def test_reciprocal_of_negative_forms_and_nan_where_zero_is_inside():
    rng = np.random.default_rng(2)
    _check(rng, lambda a, b: a.reciprocal(), lambda a, b: 1 / a, lo=-5, hi=-1)
    a = Affine(np.array([0.1]), np.array([[1.0]]), np.array([0.0]))
    assert np.isnan(a.reciprocal().c[0])
    assert np.isnan(Affine(np.array([0.1]), np.array([[1.0]]), np.array([0.0])).log().c[0])


def test_affine_keeps_correlation_where_intervals_do_not():
    a = Affine.from_box(np.array([[0.0]]), np.array([[1.0]]), [0], 1)[0]
    d = a - a
    assert d.interval().hi[0] < 1e-12
    iv = Interval(np.array([0.0]), np.array([1.0]))
    assert (iv - iv).hi[0] >= 1.0


def test_from_box_covers_the_box():
    lo, hi = np.array([[0.1, -2.0]]), np.array([[0.3, 5.0]])
    forms = Affine.from_box(lo, hi, [0, 1], 2)
    for j, f in enumerate(forms):
        iv = f.interval()
        assert iv.lo[0] <= lo[0, j] and iv.hi[0] >= hi[0, j]


def test_product_moves_the_squares_half_into_the_centre():
    # x = ε₁: x · x lies in [0, 1]; the product (not only sq) now gives centre ½ and radius ½
    x = Affine(np.zeros(1), np.array([[1.0, 0.0]]), np.zeros(1))
    p = x * x
    assert p.c[0] == pytest.approx(0.5)
    assert p.radius()[0] == pytest.approx(0.5, rel=1e-12)
    iv = p.interval()
    assert iv.lo[0] <= 0.0 and iv.hi[0] >= 1.0


def test_products_of_correlated_forms_contain_sampled_values():
    rng = np.random.default_rng(11)
    a, b = _forms(rng, k=4), _forms(rng, k=4)
    b = Affine(b.c, b.G + 0.8 * a.G, b.e)             # strongly correlated with a
    p = a * b
    iv = p.interval()
    for _ in range(200):
        eps = rng.choice([-1.0, 1.0], a.G.shape) * rng.uniform(0.0, 1.0, a.G.shape) ** 0.2
        va = a.c + np.sum(a.G * eps, axis=1) + a.e * rng.uniform(-1, 1, a.c.shape)
        vb = b.c + np.sum(b.G * eps, axis=1) + b.e * rng.uniform(-1, 1, b.c.shape)
        assert np.all((iv.lo <= va * vb) & (va * vb <= iv.hi))


def _exact_value(form: Affine, i: int, eps, eta: int):
    """``c + Σ G ε + η e`` of box ``i`` in exact rationals."""
    v = Fraction(float(form.c[i])) + sum(Fraction(float(g)) * Fraction(float(x))
                                          for g, x in zip(form.G[i], eps, strict=True))
    return v + eta * Fraction(float(form.e[i]))


@pytest.mark.parametrize("op", ["add", "mul"])
def test_rounding_of_sums_and_products_is_covered_exactly(op):
    """Checked in exact rationals: at any noise values, the exact result of the exact operands
    lies in the computed form (with its error radius), whatever the cancellation."""
    rng = np.random.default_rng(12)
    N, k = 60, 5
    a = Affine(rng.normal(size=N) * 10.0 ** rng.integers(-3, 9, N),
               rng.normal(size=(N, k)) * 10.0 ** rng.integers(-9, 6, (N, k)),
               np.abs(rng.normal(size=N)) * 10.0 ** rng.integers(-30, 0, N))
    if op == "add":     # b nearly cancels a, so the rounding is as large as it gets
        b = Affine(-a.c * (1 + rng.normal(size=N) * 1e-12), -a.G * (1 + 1e-13) + rng.normal(
            size=(N, k)) * 1e-7, np.zeros(N))
        out = a + b
    else:   # a point times a form with a zero centre: only the coefficients' rounding is left
        a = Affine(rng.normal(size=N) / 3, np.zeros((N, k)), np.zeros(N))
        b = Affine(np.zeros(N), rng.normal(size=(N, k)) / 7, np.zeros(N))
        out = a * b
    for _ in range(6):
        eps = rng.choice([-1.0, 1.0, 0.3, -0.7], (N, k))
        for i in range(N):
            for ea in ((-1, 1) if op == "add" else (0,)):
                va, vb = _exact_value(a, i, eps[i], ea), _exact_value(b, i, eps[i], 0)
                exact = va + vb if op == "add" else va * vb
                assert _exact_value(out, i, eps[i], -1) <= exact <= _exact_value(
                    out, i, eps[i], 1)
    # the cached radius (the sum sets it without another pass) bounds the total radius
    for i in range(N):
        total = sum(abs(Fraction(float(g))) for g in out.G[i]) + Fraction(float(out.e[i]))
        assert total <= Fraction(float(out.radius()[i]))


def _contains(form: Affine, eps, exact: Fraction) -> bool:
    """Whether ``c + G ε ± e`` holds ``exact`` (the form's value at the noise ``eps``)."""
    centre = Fraction(float(form.c[0])) + sum(
        Fraction(float(g)) * Fraction(float(s)) for g, s in zip(form.G[0], eps, strict=True))
    return abs(exact - centre) <= Fraction(float(form.e[0]))


def test_a_critical_point_beyond_the_double_range_is_not_dropped():
    """Found by an audit: the slope's square (sqrt) or ``lo·hi`` (reciprocal) overflowed."""
    with np.errstate(all="ignore"):
        root = Affine(np.array([1e-310]), np.array([[9e-311]]), np.array([0.0])).sqrt()
        # √(1e-310) = 1e-155 (to 16 digits), at the centre of the noise
        assert abs(Fraction(float(root.c[0])) - Fraction(1, 10 ** 155)) <= (
            Fraction(float(root.e[0])) - Fraction(1, 10 ** 170))
        a = Affine.from_box(np.array([[1e154]]), np.array([[1e156]]), [0], 1)[0]
        inverse = a.reciprocal()
    eps = -0.818
    x = Fraction(float(a.c[0])) + Fraction(float(a.G[0, 0])) * Fraction(eps)
    assert _contains(inverse, [eps], 1 / x)


def test_products_that_underflow_keep_their_error_in_the_remainder():
    """Found by an audit: 200 coefficients of 2⁻⁶⁰⁰ scaled by 0.49·2⁻⁴⁷⁴ underflow to 0."""
    k, s = 200, 0.49 * 2.0 ** -474
    a = Affine(np.array([0.0]), np.full((1, k), 2.0 ** -600), np.array([0.0]))
    eps = np.ones(k)
    assert _contains(a.scale(s), eps, Fraction(s) * k * Fraction(2) ** -600)
    b = Affine(np.array([0.0]), np.full((1, k), 2.0 ** -700), np.array([0.0]))
    product = a * b.shift(2.0 ** -400)
    exact = k * Fraction(2) ** -600 * (k * Fraction(2) ** -700 + Fraction(2) ** -400)
    assert _contains(product, eps, exact)


def test_twice_that_overflows_is_not_proved():
    """Found by an audit: ``2 x̂`` overflowed its centre to inf, and the hull [MAX, inf]
    missed the values of the form below the largest double."""
    big = np.nextafter(np.finfo(float).max / 2, np.inf)
    a = Affine.from_box(np.array([[big - 1e300]]), np.array([[big + 1e300]]), [0], 1)[0]
    with np.errstate(over="ignore", invalid="ignore"):
        hull = a.twice().interval()
    lowest = 2 * (Fraction(big) - Fraction(1e300))
    assert np.isnan(hull.lo[0]) or Fraction(float(hull.lo[0])) <= lowest
    # a batch keeps the entries that did not overflow exact
    b = Affine(np.array([1.5, big]), np.array([[0.25], [0.0]]), np.array([0.0, 0.0]))
    with np.errstate(over="ignore"):
        out = b.twice()
    assert out.c[0] == 3.0 and out.G[0, 0] == 0.5 and np.isnan(out.c[1])
