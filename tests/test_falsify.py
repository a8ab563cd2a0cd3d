"""The falsifier: minima at corners and faces of the box, the polish, the domain of its points."""

import casadi as ca
import numpy as np
import pytest
from toy_problems import face_problem

from ccm_casadi.falsify import Falsifier
from ccm_casadi.model import Model
from ccm_casadi.verify import centre_rates, rate_problem


def _corner_problem(r_opt=None, width=1e-2):
    """``x+ = x + u + 0.1`` on ``X = [0, 1]``, ``M(x) = 1 + x/2``, closed loop ``Φ(x, r)``.

    ``Φ = 0.4 + 0.3 exp((x − 1)/width) + t(r)`` with ``t = 0.1 r`` (``r_opt`` None)
    or ``t = 0.1 − 0.2 (r − r_opt)²``. The rate ``1 − Φ² M(x+)/M(x)`` is smallest
    in a narrow ridge at ``x = 1`` whose successor lies on the face ``x+ = 1``
    (so ``u = −0.1``), with ``r = 1`` or ``r = r_opt``: ``ρ* = 1 − 0.8² = 0.36``.
    The box vertex ``x = 1`` (``u`` at its centre) has its successor outside
    ``X``, and IPOPT started there, pushed inward off the ridge, ends at the
    other local minimum, ``x = 0`` (rate 0.625): the search before the polish
    reported 0.625 here.
    """
    def dynamics(x, r):
        return x + 0.1 + 0 * r, ca.DM([[1.0]])
    model = Model(dynamics=dynamics, state_box=[[0, 1]], input_box=[[-1, 1]],
                  parameter_box=[[0, 1]], dt=1.0, name="corner")
    x, r = ca.SX.sym("x", 1), ca.SX.sym("r", 1)
    tail = 0.1 * r if r_opt is None else 0.1 - 0.2 * (r - r_opt) ** 2
    phi = 0.4 + 0.3 * ca.exp((x - 1) / width) + tail
    metric = ca.Function("metric", [x, r], [1 + 0.5 * x, phi - 1], ["x", "r"], ["M", "K"])
    return model, metric


def _starts(falsifier, k=6, seed=0):
    box = falsifier.box
    return np.random.default_rng(seed).uniform(box[:, 0], box[:, 1], (k, box.shape[0]))


def _assert_in_domain(model, falsifier, res):
    """Every point in the box (exactly) with its successor in ``X``, rates re-evaluated."""
    assert res.points.shape[0] == res.rates.size > 0
    box, X = falsifier.box, model.state_box
    assert np.all(res.points >= box[:, 0]) and np.all(res.points <= box[:, 1])
    n, m, l = model.n, model.m, model.l
    for z in res.points:
        xn = np.array(model.linearisation(z[:n], z[n:n + m], z[n + m:n + m + l])[0]).ravel()
        assert np.all(xn >= X[:, 0]) and np.all(xn <= X[:, 1])
    problem = rate_problem(model, falsifier._metric, falsifier.robust)
    np.testing.assert_array_equal(centre_rates(problem, res.points), res.rates)
    assert np.all(np.diff(res.rates) >= 0)          # worst first
    assert res.worst_rate == res.rates[0]


@pytest.mark.parametrize("robust", [False, True])
def test_corner_minimum_is_found_exactly(robust):
    model, metric = _corner_problem()
    f = Falsifier(model, metric, robust=robust)
    res = f.search(_starts(f))
    assert res.worst_rate == pytest.approx(0.36, abs=1e-8)
    z = res.points[0]
    assert z[0] == 1.0                                   # on the corner, not next to it
    assert z[-1] == 1.0                                  # r (nominal) or r̂ (robust)
    assert z[1] == pytest.approx(-0.1, abs=1e-9)         # successor on the face x+ = 1
    assert res.polished > 0
    _assert_in_domain(model, f, res)


@pytest.mark.parametrize("robust", [False, True])
def test_polish_releases_a_bound_and_finds_the_interior_optimum(robust):
    """``r*`` = 0.6 inside: the polish fixes ``x`` and ``r`` at the vertex, then releases ``r``."""
    model, metric = _corner_problem(r_opt=0.6)
    f = Falsifier(model, metric, robust=robust)
    res = f.search(_starts(f))
    assert res.worst_rate == pytest.approx(0.36, abs=1e-8)
    z = res.points[0]
    assert z[0] == 1.0
    assert z[-1] == pytest.approx(0.6, abs=1e-6)
    _assert_in_domain(model, f, res)
    # without the polish the same starts stop at the vertex r ∈ {0, 1}: 0.05 above
    plain = Falsifier(model, metric, robust=robust, polish=0).search(_starts(f))
    assert plain.polished == 0
    assert plain.worst_rate > 0.36 + 0.01
    assert plain.worst_rate >= res.worst_rate


def test_face_minimum_is_on_the_bound_not_next_to_it():
    model, metric = face_problem()
    f = Falsifier(model, metric)
    res = f.search(np.array([[0.5, 0.1, 0.5], [0.2, -0.3, 0.1]]))
    assert res.worst_rate == pytest.approx(0.5, abs=1e-12)
    z = res.points[0]
    assert z[0] == 0.0 and z[1] == 1.0                  # snapped exactly: x+ = 1
    _assert_in_domain(model, f, res)


def test_search_is_deterministic():
    model, metric = _corner_problem(r_opt=0.6)
    f = Falsifier(model, metric, robust=True)
    a, b = f.search(_starts(f)), f.search(_starts(f))
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.rates, b.rates)
    c = Falsifier(model, metric, robust=True).search(_starts(f))
    np.testing.assert_array_equal(a.points, c.points)


def test_points_stay_in_the_domain_when_snapping_leaves_it():
    """``x+ = x/2 + u`` on ``X = [0, 1]``: at ``x = 0.02``, ``u = 0.99`` the successor is on
    the face; snapping ``u`` to its bound 1 moves it to 1.01, outside ``X``."""
    def dynamics(x, r):
        return 0.5 * x + 0 * r, ca.DM([[1.0]])
    model = Model(dynamics=dynamics, state_box=[[0, 1]], input_box=[[-1, 1]],
                  parameter_box=[[0, 1]], dt=1.0, name="half")
    x, r = ca.SX.sym("x", 1), ca.SX.sym("r", 1)
    metric = ca.Function("metric", [x, r], [1 + x + 0.2 * r * x, ca.DM([[-0.3]])],
                         ["x", "r"], ["M", "K"])
    start = np.array([[0.02, 0.99, 0.5], [0.6, -0.2, 0.3]])
    f = Falsifier(model, metric)
    tried = np.array(f._polish_point(start[0], np.zeros(0)))
    problem = rate_problem(model, metric)
    assert np.isnan(centre_rates(problem, tried)).any()     # a snapped point leaves X
    res = f.search(start)
    assert res.polished > 0
    _assert_in_domain(model, f, res)
    plain = Falsifier(model, metric, polish=0).search(start)
    assert res.worst_rate <= plain.worst_rate                # the polish only adds points
    for robust in (False, True):
        g = Falsifier(model, metric, robust=robust)
        _assert_in_domain(model, g, g.search(_starts(g, k=8, seed=3)))


@pytest.mark.parametrize("kwargs", [dict(polish=-1), dict(snap=-0.1), dict(snap=0.5),
                                    dict(polish_rounds=-2)])
def test_bad_polish_settings_are_refused(kwargs):
    model, metric = face_problem()
    with pytest.raises(ValueError):
        Falsifier(model, metric, **kwargs)
