"""Tests of the geodesic controller (ccm_casadi.geodesic)."""

from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from numpy.polynomial import chebyshev as cheb

from ccm_casadi.geodesic import (
    GeodesicController,
    GeodesicSettings,
    constant_metric,
    curve_basis,
    quadrature_rule,
    random_mlp_metric,
)
from ccm_casadi.model import load_model

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cstr():
    return load_model(ROOT / "problems" / "cstr.py")


def smooth_metric(sym=ca.SX):
    """The state-dependent metric of the brief, with a path-dependent K."""
    x, r = sym.sym("x", 2), sym.sym("r", 2)
    off = 0.2 * ca.sin(x[1])
    M = ca.vertcat(ca.horzcat(1 + 0.5 * ca.tanh(x[0]) ** 2 + 0.1 * r[0], off),
                   ca.horzcat(off, 2 + ca.cos(x[0])))
    K = ca.horzcat(-0.5 + 0.3 * ca.sin(x[0] * x[1]) * r[1], -1 - 0.2 * ca.cos(x[0] + x[1]))
    return ca.Function("metric", [x, r], [M, K], ["x", "r"], ["M", "K"])


def random_points(model, count, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        yield (rng.uniform(*model.state_box.T), rng.uniform(*model.state_box.T),
               rng.uniform(*model.input_box.T), rng.uniform(*model.parameter_box.T))


def test_quadrature_rules_integrate_polynomials():
    for kind, q, exact_degree in (("gauss-legendre", 4, 7), ("clenshaw-curtis", 7, 6)):
        s, w = quadrature_rule(q, kind)
        assert np.all(np.diff(s) > 0) and 0 <= s[0] and s[-1] <= 1
        for p in range(exact_degree + 1):
            assert abs(w @ s ** p - 1.0 / (p + 1)) < 1e-14, (kind, p)


def test_basis_vanishes_at_the_ends_and_derivative_is_exact():
    B, dB = curve_basis(5, np.array([0.0, 1.0]))
    assert np.abs(B).max() < 1e-15
    s = np.linspace(0, 1, 7)
    B, dB = curve_basis(5, s)
    h = 1e-6
    Bp, _ = curve_basis(5, s + h)
    Bm, _ = curve_basis(5, s - h)
    assert np.abs((Bp - Bm) / (2 * h) - dB).max() < 1e-7


def test_settings_are_validated():
    with pytest.raises(ValueError):
        GeodesicSettings(degree=4, nodes=3)
    with pytest.raises(ValueError):
        GeodesicSettings(degree=4, nodes=6, quadrature="clenshaw-curtis")
    with pytest.raises(ValueError):
        GeodesicSettings(degree=1)
    GeodesicSettings(degree=4, nodes=7, quadrature="clenshaw-curtis")


@pytest.mark.parametrize("settings", [GeodesicSettings(),
                                      GeodesicSettings(degree=5, nodes=9,
                                                       quadrature="clenshaw-curtis")])
def test_constant_metric_gives_the_straight_line(cstr, settings):
    M = np.array([[2.0, 0.3], [0.3, 0.5]])
    K = np.array([[-0.4, -0.7]])
    ctrl = GeodesicController(cstr, constant_metric(M, K, l=2), settings)
    for x, xr, ur, rh in random_points(cstr, 20):
        res = ctrl.control(x, xr, ur, rh)
        dx = x - xr
        assert res.success and not res.fallback
        assert abs(res.energy - dx @ M @ dx) < 1e-9
        assert abs(res.distance - np.sqrt(dx @ M @ dx)) < 1e-9
        assert np.abs(res.interior).max() < 1e-8
        assert np.allclose(res.u_unsaturated, ur + K @ dx, atol=1e-9, rtol=0)
        assert np.allclose(res.u, cstr.clip_input(ur + K @ dx), atol=1e-9, rtol=0)


@pytest.mark.parametrize("which", ["smooth", "smooth-mx", "mlp"])
def test_state_dependent_metric_is_optimal(cstr, which):
    metric = {"smooth": smooth_metric(), "smooth-mx": smooth_metric(ca.MX),
              "mlp": random_mlp_metric(2, 1, 2, seed=1)}[which]
    ctrl = GeodesicController(cstr, metric)
    bent = 0
    for x, xr, ur, rh in random_points(cstr, 25, seed=1):
        res = ctrl.control(x, xr, ur, rh)
        assert res.success and not res.fallback and res.iterations > 0
        line = ctrl.straight_line(x, xr, rh)
        assert res.energy <= line.energy + 1e-12
        bent += res.energy < line.energy - 1e-6
        E, g, H = ctrl.energy_derivatives(res.interior, x, xr, rh)
        H = np.array(H)
        H = H + np.tril(H, -1).T
        assert abs(float(E) - res.energy) < 1e-14
        assert np.abs(np.array(g)).max() < 1e-8  # first-order optimality
        assert np.linalg.eigvalsh(H).min() > 0  # a minimum
        # the reported coefficients are a curve from x* to x
        assert np.allclose(cheb.chebval(-1.0, res.coefficients.T), xr, atol=1e-14)
        assert np.allclose(cheb.chebval(1.0, res.coefficients.T), x, atol=1e-14)
        ev = ctrl.evaluate_curve(res.coefficients, x, xr, rh)
        assert ev.energy == pytest.approx(res.energy, abs=1e-14)
        assert np.allclose(ur + ev.du, res.u_unsaturated, atol=1e-14)
    assert bent >= 20  # the metric really bends the geodesics


def test_warm_start_does_not_change_the_answer(cstr):
    metric = random_mlp_metric(2, 1, 2, seed=2)
    warm = GeodesicController(cstr, metric)
    cold = GeodesicController(cstr, metric, GeodesicSettings(warm_start=False))
    for x, xr, ur, rh in random_points(cstr, 15, seed=2):
        a, b = warm.control(x, xr, ur, rh), cold.control(x, xr, ur, rh)
        assert np.allclose(a.u_unsaturated, b.u_unsaturated, atol=1e-10, rtol=0)
    x, xr, ur, rh = next(random_points(cstr, 1, seed=3))
    first = warm.control(x, xr, ur, rh)
    again = warm.control(x, xr, ur, rh)  # warm start at the solution
    assert again.iterations <= 1 < first.iterations
    assert np.allclose(again.u, first.u, atol=1e-12, rtol=0)


def test_x_equal_to_reference_gives_reference_input(cstr):
    ctrl = GeodesicController(cstr, random_mlp_metric(2, 1, 2, seed=1))
    x = np.array([0.936, 0.2])
    u_ref = np.array([0.0097])
    res = ctrl.control(x, x.copy(), u_ref, [1.25, 1.375])
    assert np.array_equal(res.u, u_ref) and np.array_equal(res.u_unsaturated, u_ref)
    assert res.energy == 0.0 and res.distance == 0.0
    assert not res.saturated and not res.fallback and res.success
    assert np.all(np.isfinite(res.coefficients))


def test_control_saturates_and_says_so(cstr):
    K = np.array([[-40.0, -40.0]])
    ctrl = GeodesicController(cstr, constant_metric(np.eye(2), K, l=2))
    rh = [2.0, 2.0]
    res = ctrl.control([0.9, 0.9], [0.5, 0.5], [0.5], rh)
    assert res.saturated and res.u_unsaturated[0] < -1.0 and res.u[0] == -1.0
    res = ctrl.control([0.5, 0.5], [0.9, 0.9], [0.5], rh)
    assert res.saturated and res.u[0] == 1.0
    res = ctrl.control([0.5, 0.5], [0.501, 0.5], [0.2], rh)
    assert not res.saturated and res.u[0] == pytest.approx(0.2 + 0.04)


def test_forced_failure_falls_back_to_the_straight_line(cstr):
    metric = random_mlp_metric(2, 1, 2, seed=1)
    ctrl = GeodesicController(cstr, metric, GeodesicSettings(max_iter=0))
    for x, xr, ur, rh in random_points(cstr, 5, seed=4):
        res = ctrl.control(x, xr, ur, rh)
        line = ctrl.straight_line(x, xr, rh)
        assert res.fallback and not res.success
        assert np.all(np.isfinite(res.u)) and np.all(np.abs(res.u) <= 1.0)
        assert np.array_equal(res.interior, np.zeros(ctrl.n_interior))
        assert np.allclose(res.u, cstr.clip_input(ur + line.du), atol=0, rtol=0)
        assert res.energy == pytest.approx(line.energy)


def test_bad_inputs_are_rejected(cstr):
    ctrl = GeodesicController(cstr, smooth_metric())
    with pytest.raises(ValueError):
        ctrl.control([np.nan, 0.5], [0.5, 0.5], [0.0], [2.0, 2.0])
    with pytest.raises(ValueError):
        ctrl.control([0.5, 0.5, 0.5], [0.5, 0.5], [0.0], [2.0, 2.0])
    with pytest.raises(ValueError):
        GeodesicController(cstr, constant_metric(np.eye(3), np.ones((1, 3)), l=2))
