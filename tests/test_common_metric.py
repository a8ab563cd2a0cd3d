"""Tests of the common-metric SDP baseline (constant ``W = M⁻¹``, ``Y = K W``)."""

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from ccm_casadi.certificate import casadi_metric_batch, contraction_rates
from ccm_casadi.common_metric import (
    CommonLmi,
    CommonMetricSettings,
    bisect,
    common_metric,
    lmi_points,
    pair_rates,
    sdp_rate_at,
    state_line,
    unique_jacobians,
)
from ccm_casadi.errors import ConfigError, SolverError
from ccm_casadi.model import Model, load_model

ROOT = Path(__file__).resolve().parents[1]
TRUE_DA = np.array([1.25, 1.375])


@pytest.fixture(scope="module")
def cstr():
    return load_model(ROOT / "problems" / "cstr.py")


def coarse_settings(model, **kw):
    """A coarse state lattice plus the line x1 = 1 where the x1 mode is uncontrollable."""
    kw.setdefault("x_count", 5)
    kw.setdefault("extra_states", state_line(model, 0, 1.0, 5))
    return CommonMetricSettings(**kw)


def diagonal_model(square: bool) -> Model:
    """``x+ = diag(0.5 + 0.2 s(r), 0.3) x`` with ``B = 0``: best rate ``1 − 0.7²``.

    With ``s(r) = r`` the Jacobian is affine in ``r``; with ``s(r) = r²`` it is
    not. Both reach ``ρ(A) = 0.7`` at ``r = 1``.
    """

    def dynamics(x, r):
        s = r[0] ** 2 if square else r[0]
        f = ca.vertcat((0.5 + 0.2 * s) * x[0], 0.3 * x[1])
        return f, ca.SX.zeros(2, 1)

    return Model(dynamics=dynamics, state_box=[[-1, 1], [-1, 1]], input_box=[[-1, 1]],
                 parameter_box=[[0.0, 1.0]], dt=1.0, name="diagonal")


@pytest.mark.parametrize("square, reduction", [(False, "vertices"), (True, "grid")])
def test_known_rate_of_a_linear_system(square, reduction):
    model = diagonal_model(square)
    assert model.affine_in_parameter() is (not square)
    settings = CommonMetricSettings(x_count=3, tol=1e-3)
    result = common_metric(model, settings)
    expected = 1.0 - 0.7 ** 2
    assert result.feasible
    assert result.reduction == reduction
    assert ("exact in r" in result.message) is (not square)
    assert expected - settings.tol <= result.beta <= expected + 1e-6
    assert result.witness_rate >= result.beta - settings.witness_tol
    assert result.witness_rate <= expected + 1e-6
    assert result.bracket[1] - result.bracket[0] <= settings.tol
    # A is constant in x and u: only the distinct parameter values remain
    assert result.n_lmis == len(result.parameter_points)
    assert result.n_variables == 3 + 2
    assert result.bisection_steps == len(result.statuses) >= 10
    assert result.condition_number <= settings.kappa * (1 + 1e-6)
    np.testing.assert_allclose(result.M, np.linalg.inv(result.W), rtol=1e-10)
    np.testing.assert_allclose(result.K, result.Y @ np.linalg.inv(result.W), atol=1e-10)


def test_vertex_reduction_agrees_with_a_dense_parameter_grid(cstr):
    tol = 1e-3
    vertices = common_metric(cstr, coarse_settings(cstr, tol=tol, r_mode="vertices"),
                             check=False)
    grid = common_metric(cstr, coarse_settings(cstr, tol=tol, r_mode="grid", r_count=5),
                         check=False)
    assert cstr.affine_in_parameter()
    assert vertices.reduction == "vertices" and grid.reduction == "grid"
    assert len(vertices.parameter_points) == 4 and len(grid.parameter_points) == 25
    assert abs(vertices.beta - grid.beta) <= tol
    # exactness: the vertex pair holds at every grid value of r, not only at the vertices
    A, B = unique_jacobians(cstr, *lmi_points(cstr, grid.settings, grid.parameter_points))
    assert pair_rates(vertices.W, vertices.Y, A, B).min() >= vertices.beta - 1e-7


def test_infeasible_beta_is_reported_not_raised(cstr):
    settings = coarse_settings(cstr)
    A, B = unique_jacobians(cstr, *lmi_points(cstr, settings, [TRUE_DA]))
    lmi = CommonLmi(A, B, kappa=settings.kappa)
    record, z = lmi.solve(0.9)
    assert not record.feasible and z is None
    assert record.status == "infeasible" and "infeasible" in record.message
    record, z = lmi.solve(0.1)
    assert record.feasible and record.witness_rate >= 0.1
    assert lmi.witness_rates(z).min() == pytest.approx(record.witness_rate)
    # a bracket entirely above the achievable rate: an infeasible result, no exception
    high = CommonMetricSettings(x_count=5, beta_low=0.6, beta_high=0.9)
    outcome = bisect(lmi, high)
    assert not outcome.feasible and np.isnan(outcome.beta) and outcome.z is None
    result = common_metric(cstr, coarse_settings(cstr, beta_low=0.6, beta_high=0.9))
    assert not result.feasible and np.isnan(result.beta)
    assert result.M is None and result.certificate is None
    assert "infeasible at beta = 0.6" in result.message
    with pytest.raises(ValueError):
        result.casadi_function()


def test_solver_failures_count_as_infeasible(cstr):
    settings = coarse_settings(cstr)
    A, B = unique_jacobians(cstr, *lmi_points(cstr, settings, [TRUE_DA]))
    lmi = CommonLmi(A, B)
    record, z = lmi.solve(0.1, solver_options={"max_iter": 1})
    assert not record.feasible and z is None
    assert record.status == "user_limit" and "user_limit" in record.message
    with pytest.raises(SolverError):
        lmi.solve(0.1, solver_options={"no_such_option": 1})


def test_common_pair_passes_the_certificate_on_fresh_points(cstr):
    settings = coarse_settings(cstr, x_count=8, extra_states=state_line(cstr, 0, 1.0, 8))
    result = common_metric(cstr, settings)
    assert result.feasible and 0.19 < result.beta < 0.2125  # the x1 = 1 cap is 0.2125
    cert = result.certificate
    assert cert.counts["x"] == [25, 25] and cert.counts["r"] == [7, 7]
    assert cert.held == cert.points, f"{cert.points - cert.held} held-out points fail"
    # random points, off every lattice, through the CasADi Function of the pair
    rng = np.random.default_rng(1)
    N = 20_000
    X = rng.uniform(cstr.state_box[:, 0], cstr.state_box[:, 1], (N, cstr.n))
    U = rng.uniform(cstr.input_box[:, 0], cstr.input_box[:, 1], (N, cstr.m))
    R = rng.uniform(cstr.parameter_box[:, 0], cstr.parameter_box[:, 1], (N, cstr.l))
    fn = result.casadi_function()
    assert fn.name_in() == ["x", "r"] and fn.name_out() == ["M", "K"]
    rates = contraction_rates(casadi_metric_batch(fn), cstr, X, U, R)
    assert np.all(rates > result.beta), f"{np.sum(rates <= result.beta)} of {N} fresh points fail"
    same = contraction_rates(result.metric_batch(), cstr, X[:100], U[:100], R[:100])
    np.testing.assert_allclose(same, rates[:100], atol=1e-12)
    # the controller of a constant metric: u = u* + K (x - x*)
    u = result.control([0.6, 0.01], [0.936, 0.2], [0.1])
    np.testing.assert_allclose(u, 0.1 + result.K @ np.array([0.6 - 0.936, 0.01 - 0.2]))


def test_rate_at_one_parameter_value_is_no_slower_than_the_common_rate(cstr):
    settings = coarse_settings(cstr)
    common = common_metric(cstr, settings, check=False)
    corner = cstr.parameter_box[:, 0]
    known = sdp_rate_at(cstr, corner, settings)
    assert known.reduction == "fixed" and len(known.parameter_points) == 1
    assert known.beta >= common.beta - settings.tol
    # at Da1 = 1.15 the x1 mode is uncontrollable on x1 = 1: rate at most 1 - A11^2
    a11 = 0.99 - 0.1 * corner[0] * np.exp(0.8 * -0.1 / (0.8 - 0.1))
    assert known.beta <= 1.0 - a11 ** 2 + 1e-6
    assert known.certificate.counts["r"] == "fixed"
    assert known.certificate.held == known.certificate.points


def test_affine_metric_contains_the_constant_one(cstr):
    line = state_line(cstr, 0, 1.0, 4)
    constant = common_metric(cstr, coarse_settings(cstr, x_count=4, extra_states=line),
                             check=False)
    affine = common_metric(cstr, coarse_settings(cstr, x_count=4, extra_states=line, degree=1),
                           check=False)
    # x+ and A, B are affine in r, so W(x) of degree 1 keeps the vertex reduction exact
    assert affine.reduction == "vertices" and affine.exact_in_parameter
    assert affine.W is None and affine.W_coefficients.shape == (3, 2, 2)
    assert affine.n_variables == 3 * (3 + 2)
    assert affine.beta >= constant.beta - constant.settings.tol
    # the CasADi Function and the batch evaluator are the same pair
    rng = np.random.default_rng(2)
    X = rng.uniform(cstr.state_box[:, 0], cstr.state_box[:, 1], (50, cstr.n))
    R = np.tile(TRUE_DA, (50, 1))
    M, K = affine.metric_batch()(X, R)
    M2, K2 = casadi_metric_batch(affine.casadi_function())(X, R)
    np.testing.assert_allclose(M2, M, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(K2, K, rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError):
        affine.control([0.6, 0.01], [0.936, 0.2], [0.1])
    # degree 2: W(x+) is quadratic in r, the parameter box is gridded instead
    quadratic = common_metric(cstr, coarse_settings(cstr, x_count=3, extra_states=None,
                                                    degree=2, r_count=2, tol=0.05),
                              check=False)
    assert quadratic.reduction == "grid" and not quadratic.exact_in_parameter
    assert "not exact" in quadratic.message


@pytest.mark.parametrize("bad, field", [
    ({"r_mode": "sometimes"}, "r_mode"), ({"r_count": 1}, "r_count"),
    ({"r_count": [2, 1]}, "r_count"), ({"x_count": 0}, "x_count"),
    ({"x_count": 2.5}, "x_count"), ({"u_count": 0}, "u_count"),
    ({"heldout_x_count": 0}, "heldout_x_count"), ({"heldout_u_count": 0}, "heldout_u_count"),
    ({"degree": -1}, "degree"), ({"degree": 1.5}, "degree"), ({"kappa": 1.0}, "kappa"),
    ({"kappa": float("inf")}, "kappa"), ({"tol": 0.0}, "tol"), ({"tol": float("nan")}, "tol"),
    ({"beta_low": 0.5, "beta_high": 0.4}, "beta_low"), ({"beta_high": 1.5}, "beta_high"),
    ({"max_steps": 0}, "max_steps"), ({"witness_tol": -1e-9}, "witness_tol"),
    ({"solver": ""}, "solver"), ({"solver_options": None}, "solver_options")])
def test_settings_are_validated(bad, field):
    with pytest.raises(ConfigError, match=field):
        CommonMetricSettings(**bad)
    assert issubclass(ConfigError, ValueError)  # older callers catch ValueError


def test_default_settings_and_sequences_are_accepted():
    CommonMetricSettings()
    CommonMetricSettings(x_count=[3, 4], r_count=(2, 3), heldout_x_count=[5, 7], beta_low=-1.0)
