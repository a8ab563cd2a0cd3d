"""Tests of the offline training (ccm_casadi.training) on small CSTR and 3-state problems."""

import os
import signal
import threading
import time
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from ccm_casadi.certificate import (
    certify,
    contraction_rates,
    heldout_axis,
    linearise_batch,
    successor_inside,
)
from ccm_casadi.errors import ConfigError
from ccm_casadi.model import Model, load_model
from ccm_casadi.network import MetricNetwork
from ccm_casadi.rates import point_rates
from ccm_casadi.training import (
    TrainingSettings,
    _BatchLoss,
    _distinct_rows,
    _Gradient,
    _Hessian,
    _Iteration,
    _margins,
    _ProxHessian,
    _rates,
    _screen_rates,
    _ScreenTally,
    face_data,
    grid_data,
    points_data,
    train,
)

ROOT = Path(__file__).resolve().parents[1]

# a coarse grid and a modest rate: a constant metric reaches about 0.21 on this box,
# so a small network can be certified at 0.15 within a few rounds
SETTINGS = TrainingSettings(beta=0.15, beta_margin=0.01, x_count=4, u_count=2, r_count=2,
                            rounds=6, max_iter=150, check_points=10_000, add_per_round=300,
                            seed=3)
HIDDEN = (8, 8)


def three_state(x, r):
    """A small 3-state plant (input enters the last two states)."""
    f = ca.vertcat(0.8 * x[0] + 0.1 * x[1],
                   0.7 * x[1] + 0.1 * r[0] * ca.sin(x[0]) + 0.05 * x[2],
                   0.9 * x[2] - 0.1 * x[0] * x[1])
    return f, ca.vertcat(0, 0.1, 0.2)


@pytest.fixture(scope="module")
def cstr():
    return load_model(ROOT / "problems" / "cstr.py")


@pytest.fixture(scope="module")
def plant3():
    return Model(dynamics=three_state, state_box=[[-1, 1], [-1, 1], [-1, 1]],
                 input_box=[[-1, 1]], parameter_box=[[0.5, 1.5]], dt=1.0, name="three")


@pytest.fixture(scope="module")
def network(cstr):
    return MetricNetwork.for_model(cstr, hidden_layers=HIDDEN)


@pytest.fixture(scope="module")
def trained(cstr, network):
    lines, states = [], []
    result = train(cstr, network, SETTINGS, progress=lines.append, checkpoint=states.append)
    return result, lines, states


def _per_point_reference(network, model, data, theta, target):
    """Residuals and Jacobian of the paper's loss from CasADi's symbolic network."""
    n, m, l = model.n, model.m, model.l
    th = ca.SX.sym("theta", network.n_weights)
    rows = []
    for i in range(len(data)):
        M, K = network.symbolic(th, ca.DM(data.x[i]), ca.DM(data.r_metric[i]))
        Mn, _ = network.symbolic(th, ca.DM(data.x_next[i]), ca.DM(data.r_metric[i]))
        Phi = ca.DM(data.A[i]) + ca.mtimes(ca.DM(data.B[i]), K)
        Om = (1 - data.beta[i]) * M - ca.mtimes([Phi.T, Mn, Phi])
        if n == 2:
            a, b, c = Om[0, 0], Om[0, 1], Om[1, 1]
            lam = 0.5 * (a + c) - ca.sqrt(0.25 * (a - c) ** 2 + b ** 2 + 1e-12)
            rows.append(ca.fmax(0, target - lam))
        else:
            # λ_min through its unit eigenvector v at θ (computed apart): its value is
            # vᵀ Ω v and its derivative vᵀ (∂Ω/∂θ) v, CasADi's exact one of Ω
            v = ca.DM(np.linalg.eigh(np.array(ca.Function("om", [th], [Om])(theta)))[1][:, 0])
            rows.append(ca.fmax(0, target - ca.mtimes([v.T, Om, v])))
    r = ca.vertcat(*rows)
    f = ca.Function("f", [th], [r, ca.jacobian(r, th)])
    res, J = f(theta)
    del m, l
    return np.array(res).ravel(), np.array(J)


def _diagonal_reference(network, data, theta, floor, weight):
    """The diagonal hinges ``w·max(0, c − L_kk)`` at every state, then every successor."""
    th = ca.SX.sym("theta", network.n_weights)
    lo = np.concatenate([network.x_box[:, 0], network.r_box[:, 0]])
    hi = np.concatenate([network.x_box[:, 1], network.r_box[:, 1]])
    diag = network._diag_index()
    rows = []
    for X in (data.x, data.x_next):
        for i in range(len(data)):
            h = (ca.DM(np.concatenate([X[i], data.r_metric[i]])) - lo) * (2.0 / (hi - lo)) - 1
            layers = network._layers(th)
            for j, (W, b, a, o) in enumerate(layers):
                h = ca.mtimes(ca.reshape(W, o, a), h) + b
                h = ca.tanh(h) if j < len(layers) - 1 else h
            rows += [weight * ca.fmax(0, floor - h[k]) for k in diag]
    r = ca.vertcat(*rows)
    res, J = ca.Function("f", [th], [r, ca.jacobian(r, th)])(theta)
    return np.array(res).ravel(), np.array(J)


@pytest.mark.parametrize("which", ["cstr", "plant3"])
def test_diagonal_floor_residuals_and_jacobian_match_casadi(which, cstr, plant3):
    # the hinge on L's diagonal joins the loss, its gradient and its Gauss–Newton rows
    model = {"cstr": cstr, "plant3": plant3}[which]
    net = MetricNetwork.for_model(model, hidden_layers=(5, 4))
    # the robust pairs share each (x, r̂) among several plant parameters
    s = TrainingSettings(beta=0.2, beta_relaxed=0.1, x_count=2, u_count=2, r_count=2,
                         robust_x_count=2)
    data, _ = grid_data(model, s)
    theta = net.initial_weights(1) + 0.5 * np.random.default_rng(2).normal(size=net.n_weights)
    plain = _BatchLoss(net, data, 1e-3)
    oracle = _BatchLoss(net, data, 1e-3, diagonal_floor=0.6, diagonal_weight=0.7)
    q_ref, Jq_ref = _diagonal_reference(net, data, theta, 0.6, 0.7)
    assert 0 < (q_ref > 0).sum() < q_ref.size  # some hinges active, some not
    assert oracle.loss(theta) == pytest.approx(plain.loss(theta) + 0.5 * q_ref @ q_ref,
                                               rel=1e-12)
    r_p, J_p = plain.jacobian(theta)
    r_p, J_p = r_p.copy(), J_p.copy()
    r_a, J = oracle.jacobian(theta)
    # the contraction rows come first, one per active point
    np.testing.assert_allclose(r_a[:r_p.size], r_p, atol=1e-12)
    np.testing.assert_allclose(J[:r_p.size], J_p, atol=1e-10)
    # a hinge is one row per distinct evaluation, weighted by √(uses): the loss, the
    # gradient and Gauss–Newton's JᵀJ are those of one hinge per state and per successor
    assert len(oracle.Z) < 2 * len(data)  # the grid shares states: some rows merged
    assert r_a.size - r_p.size < (q_ref > 0).sum()
    np.testing.assert_allclose(0.5 * r_a @ r_a, 0.5 * (r_p @ r_p + q_ref @ q_ref), rtol=1e-12)
    np.testing.assert_allclose(J.T @ J, J_p.T @ J_p + Jq_ref.T @ Jq_ref, atol=1e-9)
    g_ref = J_p.T @ r_p + Jq_ref.T @ q_ref
    np.testing.assert_allclose(J.T @ r_a, g_ref, atol=1e-10)
    fresh = _BatchLoss(net, data, 1e-3, diagonal_floor=0.6, diagonal_weight=0.7)
    np.testing.assert_allclose(fresh.gradient(theta), g_ref, atol=1e-10)


def test_distinct_rows_is_numpys_unique():
    rng = np.random.default_rng(3)
    Z = rng.integers(0, 3, size=(400, 3)).astype(float) * 0.5 - 0.25
    distinct, inverse, counts = _distinct_rows(Z)
    ref, ref_inverse, ref_counts = np.unique(Z, axis=0, return_inverse=True,
                                             return_counts=True)
    np.testing.assert_array_equal(distinct, ref)
    np.testing.assert_array_equal(inverse, ref_inverse.ravel())
    np.testing.assert_array_equal(counts, ref_counts)
    np.testing.assert_array_equal(distinct[inverse], Z)
    empty = _distinct_rows(np.zeros((0, 3)))
    assert empty[0].shape == (0, 3) and empty[1].size == empty[2].size == 0


def test_rates_evaluate_each_distinct_state_once(cstr):
    # the check's rates with the network evaluated once per distinct (x, r̂) are the
    # rates with it evaluated at every point
    net = MetricNetwork.for_model(cstr, hidden_layers=(5, 4))
    s = TrainingSettings(beta=0.2, beta_relaxed=0.1, x_count=2, u_count=2, r_count=2,
                         robust_x_count=2)
    data, _ = grid_data(cstr, s)
    batch = net.batch(net.initial_weights(1))
    M, K = batch(data.x, data.r_metric)
    Mn, _ = batch(data.x_next, data.r_metric)
    ref = point_rates(M, Mn, data.A, data.B, K)
    assert len(_distinct_rows(np.hstack([data.x, data.r_metric]))[0]) < len(data)
    np.testing.assert_allclose(_rates(batch, data), ref, atol=1e-12)
    np.testing.assert_allclose(_rates(batch, data, chunk=7), ref, atol=1e-12)


def _random_pencils(rng, N, n, m):
    def pd():
        L = rng.standard_normal((N, n, n))
        return L @ np.swapaxes(L, 1, 2) + 0.05 * np.eye(n)
    return (pd(), pd(), 0.5 * rng.standard_normal((N, n, n)), rng.standard_normal((N, n, m)),
            0.3 * rng.standard_normal((N, m, n)))


@pytest.mark.parametrize("n,m", [(1, 1), (2, 1), (2, 2), (3, 1), (3, 2)])
def test_screen_rates_are_the_generalised_eigenvalue(n, m):
    args = _random_pencils(np.random.default_rng(n + 10 * m), 5000, n, m)
    ref = point_rates(*args)
    np.testing.assert_allclose(_screen_rates(*args), ref, rtol=0,
                               atol=1e-11 * max(1.0, np.abs(ref).max()))


def test_screen_rates_at_known_roots():
    # Φ = diag(√d) and M+ = M = I: the eigenvalues are d; a triple root is the worst case
    # of the closed form (found to about ε^(1/3))
    N = 4
    d = np.array([[0.7, 0.7, 0.7], [0.9, 0.2, 0.1], [0.5, 0.5, 0.1], [0.3, 0.6, 0.6]])
    A = np.zeros((N, 3, 3))
    A[:, range(3), range(3)] = np.sqrt(d)
    eye = np.tile(np.eye(3), (N, 1, 1))
    got = _screen_rates(eye, eye, A, np.zeros((N, 3, 1)), np.zeros((N, 1, 3)))
    np.testing.assert_allclose(got, 1.0 - d.max(axis=1), rtol=0, atol=1e-7)
    args = _random_pencils(np.random.default_rng(4), 50, 4, 1)  # n > 3: point_rates itself
    np.testing.assert_array_equal(_screen_rates(*args), point_rates(*args))


def _screen_case(model, seed=1):
    """A network and points whose margins are mostly positive, a tenth of them not."""
    net = MetricNetwork.for_model(model, hidden_layers=(5, 4))
    data, _ = grid_data(model, TrainingSettings(beta=0.2, x_count=5, u_count=3, r_count=2))
    theta = net.initial_weights(seed)
    rng = np.random.default_rng(seed)
    offset = np.where(rng.random(len(data)) < 0.1, rng.uniform(-0.05, 0.0, len(data)),
                      rng.uniform(0.01, 0.5, len(data)))
    return net, theta, replace(data, beta=_rates(net.batch(theta), data) - offset)


@pytest.mark.parametrize("which", ["cstr", "plant3"])
def test_float32_screen_gives_the_float64_decisions(which, cstr, plant3):
    # the check decides on margins <= 0 and on the smallest one: with the float32 screen
    # those are float64 margins (the rest are float32's, within 1e-5)
    net, theta, data = _screen_case({"cstr": cstr, "plant3": plant3}[which])
    exact = _margins(net.batch(theta), data)
    tally = _ScreenTally()
    screened = _margins(net.batch(theta), data, screen=net.batch(theta, np.float32),
                        tally=tally)
    assert tally.fallbacks == 0 and 0 < tally.rated_again < data.x.shape[0]
    assert tally.rated_again >= np.sum(exact <= 0)  # every margin <= 0 is near a decision
    assert np.any(exact <= 0) and np.any(exact > 0)
    bad = exact <= 0
    np.testing.assert_array_equal(screened <= 0, bad)
    np.testing.assert_allclose(screened[bad], exact[bad], rtol=0, atol=1e-14)
    assert abs(screened.min() - exact.min()) <= 1e-14
    np.testing.assert_allclose(screened, exact, rtol=0, atol=1e-5)
    assert np.any(screened != exact)  # the screen was used: not every point was rated twice


def test_float32_screen_gives_the_smallest_margin_when_none_is_near_zero(cstr):
    # every margin well above 0: only the points near the smallest are rated again
    net, theta, data = _screen_case(cstr)
    data = replace(data, beta=data.beta - 0.1)
    exact = _margins(net.batch(theta), data)
    screened = _margins(net.batch(theta), data, screen=net.batch(theta, np.float32))
    assert exact.min() > 0.05
    assert np.argmin(screened) == np.argmin(exact)
    assert abs(screened.min() - exact.min()) <= 1e-14  # float32 is about 1e-7 off
    assert np.sum(screened != exact) > 0.9 * exact.size


def test_a_screen_that_disagrees_falls_back_to_float64(cstr):
    # a screen off by about 0.01, far more than float32's rounding (each metric scaled by
    # its own factor): the points rated twice disagree, so every point is rated in float64
    net, theta, data = _screen_case(cstr)
    float64 = net.batch(theta)

    def wrong(X, R):
        M, K = float64(X, R)
        return M * (1.0 + 0.01 * np.sin(1e3 * X[:, :1]))[:, :, None], K

    exact = _margins(float64, data)
    rough = _margins(wrong, data)
    assert np.max(np.abs(rough - exact)) > 1e-3
    assert np.mean(rough <= max(0.0, rough.min()) + 1e-3) < 0.25  # not the other fallback
    tally = _ScreenTally()
    np.testing.assert_array_equal(_margins(float64, data, screen=wrong, tally=tally), exact)
    assert tally == _ScreenTally(rated_again=len(data), fallbacks=1)


def test_a_screen_that_is_not_finite_somewhere_gives_the_float64_margins(cstr):
    # NaN where float64 is finite (the first state's metric): near a decision, and a
    # disagreement, so every point is rated in float64
    net, theta, data = _screen_case(cstr)
    float64, float32 = net.batch(theta), net.batch(theta, np.float32)

    def nan_somewhere(X, R):
        M, K = float32(X, R)
        M[np.all(X == data.x[0], axis=1)] = np.nan
        return M, K

    assert np.isnan(_margins(nan_somewhere, data)).any()
    tally = _ScreenTally()
    np.testing.assert_array_equal(_margins(float64, data, screen=nan_somewhere, tally=tally),
                                  _margins(float64, data))
    assert tally == _ScreenTally(rated_again=len(data), fallbacks=1)


def test_a_screen_with_most_points_near_a_decision_rates_all_in_float64(cstr):
    net, theta, data = _screen_case(cstr)
    data = replace(data, beta=data.beta + 0.3)  # most margins now below 0
    exact = _margins(net.batch(theta), data)
    assert np.mean(exact <= 0) > 0.5
    tally = _ScreenTally()
    screened = _margins(net.batch(theta), data, screen=net.batch(theta, np.float32),
                        tally=tally)
    np.testing.assert_array_equal(screened, exact)
    assert tally == _ScreenTally(rated_again=len(data), fallbacks=0)  # no disagreement


@pytest.mark.parametrize("which", ["cstr", "plant3"])
def test_batch_jacobian_matches_casadi(which, cstr, plant3):
    model = {"cstr": cstr, "plant3": plant3}[which]
    net = MetricNetwork.for_model(model, hidden_layers=(5, 4))
    s = TrainingSettings(beta=0.2, beta_relaxed=0.1, x_count=2, u_count=2, r_count=2,
                         robust_x_count=2)
    data, _ = grid_data(model, s)
    theta = net.initial_weights(1) + 0.3 * np.random.default_rng(0).normal(size=net.n_weights)
    oracle = _BatchLoss(net, data, 1e-3)
    res_ref, J_ref = _per_point_reference(net, model, data, theta, 2e-3)
    np.testing.assert_allclose(oracle.residuals(theta).ravel(), res_ref, atol=1e-12)
    active = res_ref > 0
    assert 0 < active.sum()
    r_a, J = oracle.jacobian(theta)
    np.testing.assert_allclose(r_a, res_ref[active], atol=1e-12)
    np.testing.assert_allclose(J, J_ref[active], atol=1e-10)
    fresh = _BatchLoss(net, data, 1e-3)  # the gradient-only pass
    np.testing.assert_allclose(fresh.gradient(theta), J_ref.T @ res_ref, atol=1e-10)


def test_ipopt_callbacks_write_the_oracle_values_into_casadi_buffers(cstr):
    # IPOPT reads these through eval_buffer (no DM per call): the values it gets must be
    # the oracle's, the Hessian the upper triangle of σ (JᵀJ + μ I), column by column
    net = MetricNetwork.for_model(cstr, hidden_layers=(5, 4))
    data, _ = grid_data(cstr, TrainingSettings(beta=0.2, x_count=2, u_count=2, r_count=2))
    theta = net.initial_weights(1) + 0.3 * np.random.default_rng(0).normal(size=net.n_weights)
    oracle, P = _BatchLoss(net, data, 1e-3), net.n_weights
    f, g = _Gradient(oracle, P)(theta, ca.DM.zeros(0, 1))
    assert float(f) == oracle.loss(theta)
    np.testing.assert_array_equal(np.array(g).ravel(), oracle.gradient(theta))
    _, J = oracle.jacobian(theta)
    dense = 0.5 * (J.T @ J + 0.25 * np.eye(P))
    H = np.array(_Hessian(oracle, P, 0.25)(theta, ca.DM.zeros(0, 1), 0.5, ca.DM.zeros(0, 1)))
    np.testing.assert_allclose(H, np.triu(dense), rtol=1e-12, atol=1e-12)
    prox = _ProxHessian(oracle, P)(theta, np.concatenate([theta, [0.25]]), 0.5,
                                   ca.DM.zeros(0, 1))
    np.testing.assert_allclose(np.array(prox), np.triu(dense), rtol=1e-12, atol=1e-12)


def test_weight_decay_adds_the_ridge_term_to_loss_gradient_and_hessian(cstr):
    # ½ λ ‖θ‖² joins the loss, λ θ its gradient and λ I the Gauss–Newton Hessian, on top of
    # the hinges (whose values the plain oracle gives); λ = 0 is the plain oracle, bit for bit
    net = MetricNetwork.for_model(cstr, hidden_layers=(5, 4))
    data, _ = grid_data(cstr, TrainingSettings(beta=0.2, x_count=2, u_count=2, r_count=2))
    theta = net.initial_weights(1) + 0.3 * np.random.default_rng(0).normal(size=net.n_weights)
    P, lam = net.n_weights, 0.03
    plain = _BatchLoss(net, data, 1e-3, diagonal_floor=0.6)
    ridge = _BatchLoss(net, data, 1e-3, diagonal_floor=0.6, weight_decay=lam)
    zero = _BatchLoss(net, data, 1e-3, diagonal_floor=0.6, weight_decay=0.0)
    assert ridge.loss(theta) == pytest.approx(plain.loss(theta) + 0.5 * lam * theta @ theta,
                                              rel=1e-14)
    np.testing.assert_allclose(ridge.gradient(theta), plain.gradient(theta) + lam * theta,
                               rtol=1e-13, atol=1e-15)
    assert zero.loss(theta) == plain.loss(theta)
    np.testing.assert_array_equal(zero.gradient(theta), plain.gradient(theta))
    # the gradient is the loss's: central differences along a random direction
    d = np.random.default_rng(1).normal(size=P)
    h = 1e-6
    slope = (ridge.loss(theta + h * d) - ridge.loss(theta - h * d)) / (2 * h)
    assert slope == pytest.approx(ridge.gradient(theta) @ d, rel=1e-5)
    _, J = ridge.jacobian(theta)
    dense = 0.5 * (J.T @ J + (0.25 + lam) * np.eye(P))
    H = np.array(_Hessian(ridge, P, 0.25)(theta, ca.DM.zeros(0, 1), 0.5, ca.DM.zeros(0, 1)))
    np.testing.assert_allclose(H, np.triu(dense), rtol=1e-12, atol=1e-12)
    prox = _ProxHessian(ridge, P)(theta, np.concatenate([theta, [0.25]]), 0.5,
                                  ca.DM.zeros(0, 1))
    np.testing.assert_allclose(np.array(prox), np.triu(dense), rtol=1e-12, atol=1e-12)
    f, g = _Gradient(ridge, P)(theta, ca.DM.zeros(0, 1))
    assert float(f) == ridge.loss(theta)
    np.testing.assert_array_equal(np.array(g).ravel(), ridge.gradient(theta))


def test_the_damping_model_holds_the_ridge_term(cstr):
    # with a ridge that dominates the loss, the loss is the Gauss–Newton model's quadratic
    # to within the hinges, so a long step has a ratio of actual to predicted decrease
    # near 1 and the damping falls (μ / 3); a model without λθ in its gradient would see no
    # decrease predicted (μ × 4), one without ½ λ ‖d‖² would predict 5/3 of it (μ kept)
    net = MetricNetwork.for_model(cstr, hidden_layers=(5, 4))
    data, _ = grid_data(cstr, TrainingSettings(beta=0.2, x_count=2, u_count=2, r_count=2))
    theta = net.initial_weights(1) + 0.3 * np.random.default_rng(0).normal(size=net.n_weights)
    ridge = _BatchLoss(net, data, 1e-3, weight_decay=1e4)
    H, none = _Hessian(ridge, net.n_weights, 0.25), ca.DM.zeros(0, 1)
    H(theta, none, 1.0, none)
    H(0.2 * theta, none, 1.0, none)   # without ½ λ ‖d‖² the ratio would be 0.6: μ kept
    assert H.mu == pytest.approx(0.25 / 3.0)


def test_the_stall_test_watches_the_hinges_not_the_ridge(cstr):
    # a solve whose hinges keep falling is not stalled even when the whole loss, most of it
    # the ridge term, falls by less than 10 % over the window
    net = MetricNetwork.for_model(cstr, hidden_layers=(5, 4))
    data, _ = grid_data(cstr, TrainingSettings(beta=0.2, x_count=2, u_count=2, r_count=2))
    theta = net.initial_weights(1)
    oracle = _BatchLoss(net, data, 1e-3, weight_decay=1.0)
    assert not oracle.done(theta)
    ridge = oracle.ridge(theta)
    falling = _Iteration(oracle, net.n_weights, lambda f, sat: None)
    flat = _Iteration(oracle, net.n_weights, lambda f, sat: None)
    for k in range(40):
        hinges = 1e-3 * 0.8 ** k
        falling.eval([ca.DM(theta), ca.DM(ridge + hinges)] + [ca.DM()] * 4)
        flat.eval([ca.DM(theta), ca.DM(ridge + 1e-3)] + [ca.DM()] * 4)
    assert ridge > 10 * 1e-3 and not falling.stalled and flat.stalled


def test_weight_decay_keeps_the_weights_smaller(cstr):
    # the same small training with and without the ridge term: both satisfy their points,
    # and the decayed pair's weights are shorter; a ridge too strong for 44 points leaves
    # some unsatisfied (its solve stalls on the hinges' part of the loss)
    s = TrainingSettings(beta=0.2, x_count=3, u_count=2, r_count=2, rounds=2, max_iter=300,
                         check_points=200, verifier_boxes=0)
    net = MetricNetwork.for_model(cstr, hidden_layers=(5, 4))
    plain = train(cstr, net, s)
    # 0 trains exactly as no ridge term at all (the default, None), bit for bit
    np.testing.assert_array_equal(train(cstr, net, replace(s, weight_decay=0.0)).weights,
                                  plain.weights)
    decayed = train(cstr, net, replace(s, weight_decay=1e-5))
    assert plain.rounds[0].fraction_satisfied == decayed.rounds[0].fraction_satisfied == 1.0
    strong = train(cstr, net, replace(s, weight_decay=1e-4))
    assert strong.rounds[0].status == "Stalled" and strong.rounds[0].fraction_satisfied < 1.0
    assert np.linalg.norm(decayed.weights) < 0.9 * np.linalg.norm(plain.weights)


def test_small_training_reaches_zero_loss(cstr, trained):
    result, lines, states = trained
    last = result.rounds[-1]
    assert result.converged, [(r.loss, r.violations) for r in result.rounds]
    assert len(result.rounds) <= SETTINGS.rounds
    assert last.fraction_satisfied == 1.0 and last.violations == 0
    # the solve's time splits into the oracle's passes, JᵀJ and IPOPT's own work
    solved = [r for r in result.rounds if r.iterations > 0]
    assert solved and all(0 < r.product_seconds and 0 < r.evaluation_seconds and
                          r.product_seconds + r.evaluation_seconds <= r.solve_seconds
                          for r in solved)
    assert last.worst_check_rate > -0.5 * SETTINGS.beta_margin
    assert result.points == last.points >= len(grid_data(cstr, SETTINGS)[0])
    # every point of the initial grid satisfies the condition at the training rate
    data, _ = grid_data(cstr, SETTINGS)
    rates = contraction_rates(MetricNetwork.for_model(cstr, HIDDEN).batch(result.weights), cstr,
                              data.x, data.u, data.r_plant, data.r_metric)
    assert rates.min() >= SETTINGS.beta + SETTINGS.beta_margin
    # progress after every round and a checkpoint of the whole state after every round
    assert sum(line.startswith("round ") for line in lines) == len(result.rounds)
    assert [int(st["round"]) for st in states] == list(range(1, len(result.rounds) + 1))
    np.testing.assert_array_equal(states[-1]["weights"], result.weights)
    for value in states[-1].values():
        assert isinstance(value, np.ndarray) and value.dtype != object


def test_old_style_checkpoint_still_called(cstr, network, trained):
    result, _, _ = trained
    calls = []
    train(cstr, network, SETTINGS, initial_weights=result.weights,
          checkpoint=lambda w, rounds: calls.append((w.copy(), len(rounds))))
    assert [k for _, k in calls] == [1]
    np.testing.assert_array_equal(calls[0][0], result.weights)


def test_certificate_holds_on_points_training_never_saw(cstr, network, trained):
    result, _, _ = trained
    batch = network.batch(result.weights)
    rng = np.random.default_rng(12345)  # not the training seed
    N = 20_000
    X = rng.uniform(cstr.state_box[:, 0], cstr.state_box[:, 1], (N, cstr.n))
    U = rng.uniform(cstr.input_box[:, 0], cstr.input_box[:, 1], (N, cstr.m))
    R = rng.uniform(cstr.parameter_box[:, 0], cstr.parameter_box[:, 1], (N, cstr.l))
    inside = successor_inside(cstr, X, U, R)  # the problem training solves
    assert inside.mean() > 0.5
    rates = contraction_rates(batch, cstr, X[inside], U[inside], R[inside])
    assert np.all(rates > SETTINGS.beta), f"{np.sum(rates <= SETTINGS.beta)} fresh points fail"
    # and on a held-out grid three times denser than the training grid
    s = SETTINGS
    cert = certify(batch, cstr, s.beta, heldout_axis(s.x_count), heldout_axis(s.u_count),
                   heldout_axis(s.r_count))
    assert cert.fraction == 1.0 and cert.worst_rate > s.beta


def test_same_seed_gives_the_same_weights(cstr, network, trained):
    result, _, _ = trained
    again = train(cstr, network, SETTINGS)
    np.testing.assert_array_equal(again.weights, result.weights)
    assert [r.points for r in again.rounds] == [r.points for r in result.rounds]


def test_the_check_without_its_float32_screen_takes_the_same_decisions(cstr, network, trained):
    result, _, _ = trained
    screened = [r.rated_again for r in result.rounds]
    assert all(k > 0 for k in screened) and not any(r.screen_fallbacks for r in result.rounds)
    exact = train(cstr, network, replace(SETTINGS, screen_check=False))
    assert [r.rated_again for r in exact.rounds] == [0] * len(exact.rounds)
    assert [r.points for r in exact.rounds] == [r.points for r in result.rounds]
    assert [r.added for r in exact.rounds] == [r.added for r in result.rounds]
    np.testing.assert_array_equal(exact.weights, result.weights)


def test_insensitive_to_rounding_of_the_start(cstr, network, trained):
    """A relative change of 1e-15 in the initial weights changes no decision."""
    result, _, _ = trained
    start = network.initial_weights(SETTINGS.seed)
    again = train(cstr, network, SETTINGS, initial_weights=start * (1 + 1e-15))
    assert [r.points for r in again.rounds] == [r.points for r in result.rounds]
    assert [r.added for r in again.rounds] == [r.added for r in result.rounds]
    assert again.converged
    np.testing.assert_allclose(again.weights, result.weights, rtol=0, atol=1e-6)


def test_resuming_from_trained_weights_needs_no_work(cstr, network, trained):
    result, _, _ = trained
    resumed = train(cstr, network, SETTINGS, initial_weights=result.weights)
    assert resumed.converged and len(resumed.rounds) == 1
    assert resumed.rounds[0].iterations == 0
    np.testing.assert_array_equal(resumed.weights, result.weights)


def test_resuming_from_a_state_is_bit_identical(cstr, network, trained):
    result, _, states = trained
    assert len(states) >= 2, "the small problem should need at least two rounds"
    resumed = train(cstr, network, SETTINGS, initial_state=states[0])
    np.testing.assert_array_equal(resumed.weights, result.weights)
    assert [r.points for r in resumed.rounds] == [r.points for r in result.rounds]
    assert resumed.converged
    # a converged state needs nothing more
    done = train(cstr, network, SETTINGS, initial_state=states[-1])
    assert len(done.rounds) == len(result.rounds)
    np.testing.assert_array_equal(done.weights, result.weights)


def test_ctrl_c_stops_training_and_writes_a_checkpoint(cstr, network):
    states = []
    s = replace(SETTINGS, max_iter=100_000, rounds=50)
    timer = threading.Timer(1.0, lambda: os.kill(os.getpid(), signal.SIGINT))
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            # hard enough that it cannot finish in a second: many points, a high rate
            train(cstr, MetricNetwork.for_model(cstr, hidden_layers=(16, 16)),
                  replace(s, beta=0.3, x_count=7, u_count=3, r_count=3),
                  checkpoint=states.append)
    finally:
        timer.cancel()
    assert states and int(states[-1]["interrupted"]) == 1
    assert np.all(np.isfinite(states[-1]["weights"]))


def test_counterexamples_hook_adds_points(cstr, network):
    calls = []
    extra = np.array([[0.5, 0.3, 0.2, 1.25, 1.375, 1.25, 1.375],     # nominal
                      [0.6, 0.4, -0.1, 1.25, 1.375, 2.0, 2.0]])      # cross-parameter
    s = replace(SETTINGS, beta_relaxed=0.1)

    def hook(weights, k):
        calls.append(k)
        return extra if k == 1 else np.zeros((0, 7))

    result = train(cstr, network, s, counterexamples=hook)
    assert calls[:2] == [1, 2] and result.converged
    assert result.rounds[0].external_added == 2
    data = result.state
    x = data["data_x"]
    i = [int(np.flatnonzero(np.all(x == row[:2], axis=1))[0]) for row in extra]
    np.testing.assert_allclose(data["data_beta"][i], [s.beta + s.beta_margin,
                                                       s.beta_relaxed + s.beta_margin])


def test_defaults_derive_from_the_model_and_budget_warns(cstr, plant3):
    s = TrainingSettings(beta=0.2, beta_relaxed=0.15).resolved(cstr)
    for name in ("x_count", "u_count", "r_count", "robust_r_count", "robust_x_count",
                 "rounds", "max_iter", "check_points", "add_per_round"):
        assert isinstance(getattr(s, name), int) and getattr(s, name) > 0, name
    s3 = TrainingSettings(beta=0.2).resolved(plant3)
    assert 3 <= s3.x_count <= 9 and s3.x_count ** 3 * 9 <= 4000
    lines = []
    net = MetricNetwork.for_model(cstr, hidden_layers=(4,))
    result = train(cstr, net, replace(SETTINGS, beta=0.5, rounds=1, max_iter=5),
                   progress=lines.append)
    assert not result.converged
    assert any(line.startswith("warning:") and "budget" in line for line in lines)


def test_three_state_plant_hinges_on_lambda_min(plant3):
    # one hinge max(0, 2ε − λ_min(Ω)) per point, λ_min by LAPACK (the minors' hinges it
    # replaced fell to 1e-13 on the fermenter with points still below ε)
    net = MetricNetwork.for_model(plant3, hidden_layers=(6,))
    s = TrainingSettings(beta=0.05, x_count=3, u_count=2, r_count=2, rounds=3, max_iter=100,
                         check_points=2000, add_per_round=200, seed=1)
    data, _ = grid_data(plant3, s)
    oracle = _BatchLoss(net, data, s.epsilon)
    theta = net.initial_weights(1)
    batch = net.batch(theta)
    M, K = batch(data.x, data.r_metric)
    Mn, _ = batch(data.x_next, data.r_metric)
    Phi = data.A + data.B @ K
    Om = (1 - data.beta)[:, None, None] * M - np.swapaxes(Phi, 1, 2) @ Mn @ Phi
    lam = np.linalg.eigvalsh(Om)[:, 0]
    res = oracle.residuals(theta)
    assert res.shape == (len(data), 1) and (res > 0).any() and (res == 0).any()
    np.testing.assert_allclose(res[:, 0], np.maximum(0, 2 * s.epsilon - lam), atol=1e-12)
    # weights that overflow give NaN, as the closed forms do for n ≤ 2, not an exception
    with np.errstate(all="ignore"):
        assert np.isnan(_BatchLoss(net, data, s.epsilon).loss(theta * 1e200))
    result = train(plant3, net, s)
    assert result.rounds[0].fraction_satisfied == 1.0
    assert result.rounds[0].iterations > 0


def test_face_points_put_the_successor_on_the_box(cstr):
    X = np.array([[0.5, 0.2], [0.9, 1.0], [0.2, -0.1]])
    R = np.tile([1.25, 1.375], (3, 1))
    data = face_data(cstr, X, R, R, 0.2)
    assert len(data) > 0
    box = cstr.state_box
    on_face = np.isclose(data.x_next[:, 1:2], box[1]).any(axis=1)
    assert on_face.all()  # only x2 is actuated in the CSTR
    assert np.all((data.u >= -1) & (data.u <= 1))
    xn, A, B = linearise_batch(cstr, data.x, data.u, data.r_plant)
    np.testing.assert_allclose(xn, data.x_next, atol=1e-12)
    assert np.all((data.x_next >= box[:, 0]) & (data.x_next <= box[:, 1]))
    np.testing.assert_array_equal(data.A, A)


def test_points_data_drops_transitions_leaving_the_box(cstr):
    rng = np.random.default_rng(0)
    N = 500
    X = rng.uniform(cstr.state_box[:, 0], cstr.state_box[:, 1], (N, 2))
    U = rng.uniform(-1.0, 1.0, (N, 1))
    R = rng.uniform(cstr.parameter_box[:, 0], cstr.parameter_box[:, 1], (N, 2))
    R_hat = rng.uniform(cstr.parameter_box[:, 0], cstr.parameter_box[:, 1], (N, 2))
    data, dropped = points_data(cstr, X, U, R, R_hat, 0.2)
    xn, A, B = linearise_batch(cstr, X, U, R)
    box = cstr.state_box
    keep = np.all((xn >= box[:, 0]) & (xn <= box[:, 1]), axis=1)
    assert 0 < dropped == int((~keep).sum()) < N
    assert len(data) == N - dropped
    np.testing.assert_array_equal(data.x, X[keep])
    np.testing.assert_array_equal(data.u, U[keep])
    np.testing.assert_array_equal(data.x_next, xn[keep])
    np.testing.assert_array_equal(data.A, A[keep])
    np.testing.assert_array_equal(data.B, B[keep])
    np.testing.assert_array_equal(data.r_plant, R[keep])
    np.testing.assert_array_equal(data.r_metric, R_hat[keep])
    np.testing.assert_array_equal(data.beta, 0.2)
    assert np.all((data.x_next >= box[:, 0]) & (data.x_next <= box[:, 1]))
    # a hot reactor heated further leaves the box: x2 = 1.1, u = 1
    hot, dropped = points_data(cstr, np.array([[0.5, 1.1]]), np.array([[1.0]]),
                               np.array([[1.25, 1.375]]), np.array([[1.25, 1.375]]), 0.2)
    assert dropped == 1 and len(hot) == 0


def test_grid_data_with_robust_pairs(cstr):
    s = replace(SETTINGS, beta_relaxed=0.1, robust_r_count=2, robust_x_count=3)
    data, dropped = grid_data(cstr, s)
    nominal = data.beta == s.beta + s.beta_margin
    robust = data.beta == s.beta_relaxed + s.beta_margin
    assert np.all(nominal | robust) and nominal.any() and robust.any()
    # nominal points: r̂ = r on the grid; robust points: every ordered pair with r̂ ≠ r
    np.testing.assert_array_equal(data.r_metric[nominal], data.r_plant[nominal])
    assert np.all(np.any(data.r_metric[robust] != data.r_plant[robust], axis=1))
    pairs = {(tuple(a), tuple(b))
             for a, b in zip(data.r_metric[robust], data.r_plant[robust], strict=True)}
    assert len(pairs) == 4 * 3
    total = 4 ** 2 * 2 * 2 ** 2 + len(pairs) * 3 ** 2 * 2
    assert len(data) + dropped == total
    packed = data.packed()
    assert packed.shape == (2 + 2 + 4 + 2 + 2 + 1, len(data))
    # CasADi's column-major vec of A in rows 4..7
    np.testing.assert_array_equal(packed[4:8, 0], data.A[0].T.reshape(-1))


def test_closed_form_rates_match_the_eigenvalue_certificate(cstr, network):
    from ccm_casadi.rates import point_rates
    from ccm_casadi.training import _rates_2x2

    data, _ = grid_data(cstr, replace(SETTINGS, beta_relaxed=0.1))
    theta = network.initial_weights(2) + 0.2 * np.random.default_rng(1).normal(
        size=network.n_weights)
    batch = network.batch(theta)
    M, K = batch(data.x, data.r_metric)
    Mn, _ = batch(data.x_next, data.r_metric)
    np.testing.assert_allclose(_rates_2x2(M, Mn, data.A, data.B, K),
                               point_rates(M, Mn, data.A, data.B, K), rtol=0, atol=1e-11)


@pytest.mark.parametrize("bad, field", [
    ({"beta": 0.0}, "beta"), ({"beta": 1.2}, "beta"), ({"beta": float("nan")}, "beta"),
    ({"beta_relaxed": -0.1}, "beta_relaxed"), ({"epsilon": 0.0}, "epsilon"),
    ({"beta_margin": -0.01}, "beta_margin"), ({"beta": 0.99, "beta_margin": 0.02}, "beta_margin"),
    ({"x_count": 0}, "x_count"), ({"u_count": 2.5}, "u_count"), ({"r_count": True}, "r_count"),
    ({"robust_r_count": 1}, "robust_r_count"), ({"robust_x_count": 0}, "robust_x_count"),
    ({"robust_check_x_count": -3}, "robust_check_x_count"), ({"rounds": 0}, "rounds"),
    ({"max_iter": 0}, "max_iter"), ({"inner_iter": 0}, "inner_iter"),
    ({"damping": 0.0}, "damping"), ({"check_points": 0}, "check_points"),
    ({"add_per_round": 0}, "add_per_round"), ({"hessian": "newton"}, "hessian"),
    ({"seed": -1}, "seed"), ({"face_points": "yes"}, "face_points"),
    ({"diagonal_floor": -0.1}, "diagonal_floor"),
    ({"diagonal_weight": float("inf")}, "diagonal_weight"),
    ({"diagonal_weight": 0.0}, "diagonal_weight"), ({"screen_check": 1}, "screen_check"),
    ({"weight_decay": -1e-4}, "weight_decay"), ({"weight_decay": float("nan")}, "weight_decay"),
    ({"weight_decay": "1e-4"}, "weight_decay")])
def test_settings_refuse_bad_values(bad, field):
    kw = {"beta": 0.2, **bad}
    with pytest.raises(ConfigError, match=field):
        TrainingSettings(**kw)


def test_none_sizes_stay_allowed_and_resolve(cstr):
    s = TrainingSettings(beta=0.2, beta_relaxed=None)
    assert s.x_count is None and s.rounds is None
    r = s.resolved(cstr)
    assert all(isinstance(getattr(r, f), int) for f in ("x_count", "rounds", "add_per_round"))
    with pytest.raises(ConfigError, match="rounds"):
        replace(r, rounds=0)


def test_limited_memory_survives_a_gradient_with_no_active_residual(cstr):
    # L-BFGS can step to a point where every hinge is inactive: the gradient is then zero
    # (it used to fail with a reshape error, which IPOPT reported as Invalid_Number_Detected)
    net = MetricNetwork.for_model(cstr, (6, 6))
    s = TrainingSettings(beta=0.15, beta_relaxed=0.1, x_count=3, u_count=2, r_count=2,
                         robust_r_count=2, robust_x_count=3, rounds=1, max_iter=30,
                         check_points=300, hessian="limited-memory")
    result = train(cstr, net, s)
    assert result.rounds[0].status != "Invalid_Number_Detected"
    oracle = _BatchLoss(net, grid_data(cstr, s)[0], s.epsilon)
    theta = result.weights
    assert np.all(np.isfinite(oracle.gradient(theta)))


def test_training_runs_on_one_blas_thread(cstr, network):
    """The pair must not depend on the machine's cores: BLAS is limited to one thread."""
    from threadpoolctl import threadpool_info, threadpool_limits

    seen = []

    def counterexamples(weights, round_):
        seen.append({p["filepath"]: p["num_threads"] for p in threadpool_info()
                     if p["user_api"] == "blas"})
        return np.zeros((0, cstr.n + cstr.m + 2 * cstr.l))

    s = TrainingSettings(beta=0.15, x_count=3, u_count=2, r_count=2, rounds=1, max_iter=5)
    def blas_threads():
        return {p["filepath"]: p["num_threads"] for p in threadpool_info()
                if p["user_api"] == "blas"}

    with threadpool_limits(limits=2, user_api="blas"):
        train(cstr, network, s, counterexamples=counterexamples)
        after = blas_threads()
        with threadpool_limits(limits=2, user_api="blas"):
            expected = blas_threads()        # every library, CasADi's loaded now, at 2 or its most
    assert seen and all(t == 1 for threads in seen for t in threads.values())
    # CasADi's own OpenBLAS (IPOPT's MUMPS) is limited too, and given back afterwards
    assert any("libcasadi-tp-openblas" in f for f in seen[0])
    assert set(after) == set(seen[0]) and after == expected


def test_verifier_is_asked_only_after_convergence_and_sets_the_rates(cstr, network):
    """The verifier's rows carry their own rate; training goes on until it has none."""
    calls = []
    extra = np.array([[0.55, 0.35, 0.1, 1.25, 1.375, 1.25, 1.375, 0.4]])

    def verifier(weights, k):
        calls.append(k)
        return extra if len(calls) == 1 else np.zeros((0, 8))

    result = train(cstr, network, SETTINGS, verifier=verifier)
    assert result.converged and len(calls) == 2
    by_round = {r.round: r for r in result.rounds}
    for k in calls:              # asked only where everything else had passed
        assert by_round[k].violations == 0 and by_round[k].external_added == 0
    assert by_round[calls[0]].verifier_added == 1 and by_round[calls[1]].verifier_added == 0
    assert calls[1] > calls[0] and result.rounds[-1].round == calls[1]
    x = result.state["data_x"]
    i = int(np.flatnonzero(np.all(x == extra[0, :2], axis=1))[0])
    assert result.state["data_beta"][i] == 0.4


def test_counterexample_rates_must_be_below_one(cstr, network):
    bad = np.array([[0.55, 0.35, 0.1, 1.25, 1.375, 1.25, 1.375, 1.0]])
    with pytest.raises(ValueError, match="below 1"):
        train(cstr, network, replace(SETTINGS, rounds=1, max_iter=2),
              counterexamples=lambda w, k: bad)


def test_ctrl_c_during_the_verifier_stops_it_at_once(cstr, network):
    """The branch and bound may run for minutes: a Ctrl-C there is not held until it ends."""
    states, progress = [], []

    def verifier(weights, k):
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(200):              # a long search, 10 s, that the signal cuts short
            time.sleep(0.05)
            progress.append(1)
        return np.zeros((0, 8))

    with pytest.raises(KeyboardInterrupt):
        train(cstr, network, SETTINGS, checkpoint=states.append, verifier=verifier)
    assert len(progress) < 200
    assert states and int(states[-1]["interrupted"]) == 1
