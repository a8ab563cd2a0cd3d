"""Tests of the eigenvalue certificates (ccm_casadi.certificate) on plants with known rates."""

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

from ccm_casadi.certificate import (
    box_grid,
    certify,
    contraction_rates,
    heldout_axis,
    linearise_batch,
    robust_rate,
)
from ccm_casadi.model import Model


def linear_model(A, B, r_box=((0.0, 1.0),)) -> Model:
    """``x+ = A x + B u`` (no dependence on r) on the box ``[-1, 1]^n``."""
    A, B = np.asarray(A, float), np.asarray(B, float)
    n, m = B.shape

    def dynamics(x, r):
        return ca.mtimes(ca.DM(A), x), ca.DM(B)

    return Model(dynamics=dynamics, state_box=[[-1.0, 1.0]] * n, input_box=[[-1.0, 1.0]] * m,
                 parameter_box=list(r_box), dt=1.0, name="linear")


def constant(M, K):
    """Batch evaluator of a constant pair."""
    M, K = np.asarray(M, float), np.asarray(K, float)

    def evaluate(X, R):
        N = np.atleast_2d(X).shape[0]
        return np.broadcast_to(M, (N, *M.shape)).copy(), np.broadcast_to(K, (N, *K.shape)).copy()

    return evaluate


def uniform_points(model, N, seed):
    rng = np.random.default_rng(seed)
    return tuple(rng.uniform(b[:, 0], b[:, 1], (N, b.shape[0])) for b in
                 (model.state_box, model.input_box, model.parameter_box))


@pytest.mark.parametrize("a", [(0.5, 0.3), (-0.8, 0.1), (0.2, 0.9)])
@pytest.mark.parametrize("scale", [1.0, 7.0])
def test_identity_metric_on_a_diagonal_plant(a, scale):
    """M = s I, K = 0, A = diag(a), B = 0: rate 1 − max a², whatever s."""
    model = linear_model(np.diag(a), np.zeros((2, 1)))
    X, U, R = uniform_points(model, 200, 0)
    rates = contraction_rates(constant(scale * np.eye(2), np.zeros((1, 2))), model, X, U, R)
    np.testing.assert_allclose(rates, 1.0 - max(v ** 2 for v in a), rtol=0, atol=1e-12)


def test_feedback_enters_as_a_plus_b_k():
    """A = diag(a, b), B = e2, K = [0, c − b]: Φ = diag(a, c), rate 1 − max(a², c²)."""
    a, b, c = 0.4, 1.3, -0.6
    model = linear_model(np.diag([a, b]), [[0.0], [1.0]])
    X, U, R = uniform_points(model, 100, 1)
    metric = constant(np.diag([2.0, 0.5]), [[0.0, c - b]])
    rates = contraction_rates(metric, model, X, U, R)
    np.testing.assert_allclose(rates, 1.0 - max(a ** 2, c ** 2), rtol=0, atol=1e-12)
    # without the feedback the open loop is unstable: a negative rate
    open_loop = contraction_rates(constant(np.eye(2), [[0.0, 0.0]]), model, X, U, R)
    np.testing.assert_allclose(open_loop, 1.0 - b ** 2, rtol=0, atol=1e-12)


def test_general_constant_pair_matches_a_generalised_eigenvalue():
    """Rate = 1 − λ_max of the pencil (Φᵀ M Φ, M) for a random constant pair."""
    rng = np.random.default_rng(2)
    for _ in range(5):
        A, B = rng.normal(0, 0.6, (3, 3)), rng.normal(0, 1.0, (3, 2))
        L = rng.normal(0, 1.0, (3, 3))
        M, K = L @ L.T + 0.5 * np.eye(3), rng.normal(0, 0.3, (2, 3))
        model = linear_model(A, B)
        X, U, R = uniform_points(model, 5, 3)
        Phi = A + B @ K
        expected = 1.0 - scipy.linalg.eigh(Phi.T @ M @ Phi, M, eigvals_only=True)[-1]
        rates = contraction_rates(constant(M, K), model, X, U, R)
        np.testing.assert_allclose(rates, expected, rtol=0, atol=1e-10)


def test_metric_is_evaluated_at_x_and_at_the_successor():
    """x+ = x / 2 with M(x) = 1 + x²: rate 1 − (1/4)(1 + x²/4)/(1 + x²)."""
    def dynamics(x, r):
        return 0.5 * x, ca.DM.zeros(1, 1)

    model = Model(dynamics, [[-2.0, 2.0]], [[-1.0, 1.0]], [[0.0, 1.0]], 1.0)

    def metric(X, R):
        X = np.atleast_2d(X)
        return (1.0 + X[:, :, None] ** 2), np.zeros((X.shape[0], 1, 1))

    X, U, R = uniform_points(model, 300, 4)
    x = X[:, 0]
    expected = 1.0 - 0.25 * (1.0 + 0.25 * x ** 2) / (1.0 + x ** 2)
    np.testing.assert_allclose(contraction_rates(metric, model, X, U, R), expected,
                               rtol=0, atol=1e-12)


def mismatch_model():
    """``x+ = diag(r, 0.5) x + e1 u``, r ∈ [0, 0.4]; a pair with K(r̂) = [c − r̂, 0]."""
    def dynamics(x, r):
        return ca.vertcat(r[0] * x[0], 0.5 * x[1]), ca.vertcat(1, 0)

    model = Model(dynamics, [[-1.0, 1.0], [-1.0, 1.0]], [[-1.0, 1.0]], [[0.0, 0.4]], 1.0)
    c = 0.2

    def metric(X, R):
        R = np.atleast_2d(R)
        N = R.shape[0]
        K = np.zeros((N, 1, 2))
        K[:, 0, 0] = c - R[:, 0]
        return np.broadcast_to(np.eye(2), (N, 2, 2)).copy(), K

    # Φ = diag(r − r̂ + c, 0.5): rate 1 − max((r − r̂ + c)², 0.25)
    def rate(r, r_hat):
        return 1.0 - np.maximum((r - r_hat + c) ** 2, 0.25)

    return model, metric, rate


def test_rates_with_the_estimate_different_from_the_truth():
    model, metric, rate = mismatch_model()
    X, U, R = uniform_points(model, 400, 5)
    R_hat = np.random.default_rng(6).uniform(0.0, 0.4, (400, 1))
    nominal = contraction_rates(metric, model, X, U, R)
    np.testing.assert_allclose(nominal, 0.75, rtol=0, atol=1e-12)  # Φ = diag(c, 0.5)
    robust = contraction_rates(metric, model, X, U, R, R_hat)
    np.testing.assert_allclose(robust, rate(R[:, 0], R_hat[:, 0]), rtol=0, atol=1e-12)
    assert robust.min() < nominal.min() - 0.02  # some (r̂, r) pairs contract more slowly


def test_robust_rate_over_parameter_pairs():
    model, metric, rate = mismatch_model()
    result = robust_rate(metric, model, x_count=3, u_count=2, r_count=3)
    grid = np.array([0.0, 0.2, 0.4])
    # every ordered pair (r̂, r), including r̂ = r
    assert result.rate_by_pair.shape == (9, 3)
    for r_hat, r, worst in result.rate_by_pair:
        assert r_hat in grid and r in grid
        assert worst == pytest.approx(rate(r, r_hat), abs=1e-12)
    # worst pair: r̂ = 0, r = 0.4, |Φ11| = 0.6
    assert result.beta_robust == pytest.approx(1.0 - 0.36, abs=1e-12)
    assert result.worst_point["r_hat"] == [0.0] and result.worst_point["r"] == [0.4]
    # transitions leaving the box are left out: x1+ = r x1 + u with |x1| = |u| = 1 of the
    # same sign leaves [-1, 1] for r > 0 (6 of 18 states and inputs at r = 0.2 and 0.4)
    assert result.points == 3 * (18 + 12 + 12)
    everything = robust_rate(metric, model, 3, 2, 3, successor_in_box=False)
    assert everything.points == 9 * 18
    assert everything.beta_robust == pytest.approx(result.beta_robust, abs=1e-12)


def test_certify_counts_held_points_at_the_designed_rate():
    model = linear_model(np.diag([0.5, 0.3]), np.zeros((2, 1)))
    metric = constant(np.eye(2), np.zeros((1, 2)))
    held = certify(metric, model, 0.7, x_count=5, u_count=2, r_count=2)
    assert held.points == 25 * 2 * 2 and held.excluded == 0
    assert held.held == held.points and held.fraction == 1.0
    assert held.worst_rate == pytest.approx(0.75, abs=1e-12)
    assert held.failures.shape[0] == 0
    failed = certify(metric, model, 0.8, x_count=5, u_count=2, r_count=2)
    assert failed.held == 0 and failed.fraction == 0.0
    assert failed.failures.shape == (50, 2 + 1 + 1)


def test_certify_leaves_out_transitions_that_leave_the_box():
    # x+ = 0.5 x + u leaves [-1, 1] for large |u|
    model = linear_model(np.diag([0.5, 0.5]), [[1.0], [0.0]])
    metric = constant(np.eye(2), np.zeros((1, 2)))
    cert = certify(metric, model, 0.5, x_count=5, u_count=3, r_count=2)
    # |x1/2 + u| > 1 for (x1, u) in {(0.5, 1), (1, 1), (-0.5, -1), (-1, -1)}: 4 of the 15
    # pairs, times 5 values of x2 and 2 of r
    assert cert.excluded == 4 * 5 * 2
    assert cert.points == 25 * 3 * 2 - cert.excluded == cert.points_xur.shape[0]
    xn, _, _ = linearise_batch(model, cert.points_xur[:, :2], cert.points_xur[:, 2:3],
                               cert.points_xur[:, 3:])
    assert np.all(np.abs(xn) <= 1.0)
    everything = certify(metric, model, 0.5, 5, 3, 2, successor_in_box=False)
    assert everything.points == 25 * 3 * 2 and everything.excluded == 0


@pytest.mark.parametrize("factor", [3, 4])
@pytest.mark.parametrize("train", range(2, 16))
def test_heldout_axis_is_denser_and_shares_only_the_ends(train, factor):
    held = heldout_axis(train, factor)
    assert held - 1 >= factor * (train - 1)
    a = np.linspace(0.0, 1.0, train)
    b = np.linspace(0.0, 1.0, held)
    common = [v for v in b if np.min(np.abs(a - v)) < 1e-12]
    assert len(common) == 2, f"heldout_axis({train}, {factor}) = {held} shares {common}"


@pytest.mark.parametrize("counts", [(7, 3, 3), (5, 2, 2), (8, 3, 4)])
def test_heldout_lattice_shares_only_the_box_corners(counts):
    """A CSTR-like (x, u, r) training lattice and its held-out grid."""
    x_count, u_count, r_count = counts
    box = np.array([[0.1, 1.1], [-0.1, 1.1], [-1.0, 1.0], [1.15, 3.125], [1.275, 3.438]])
    train_counts = [x_count, x_count, u_count, r_count, r_count]
    held = box_grid(box, [heldout_axis(c) for c in train_counts])
    # the training lattice is a product: a point lies on it iff every coordinate is a node
    on_train = np.ones(held.shape[0], dtype=bool)
    for j, c in enumerate(train_counts):
        nodes = np.linspace(box[j, 0], box[j, 1], c)
        on_train &= np.isclose(held[:, j, None], nodes, rtol=0, atol=1e-12).any(axis=1)
    shared = held[on_train]
    corners = box_grid(box, 2)
    assert shared.shape == corners.shape, f"{len(shared)} shared points, not only the corners"
    np.testing.assert_allclose(shared, corners, rtol=0, atol=1e-12)


def test_box_grid_order_and_single_point():
    grid = box_grid([[0.0, 1.0], [10.0, 20.0]], [2, 3])
    np.testing.assert_array_equal(grid, [[0, 10], [0, 15], [0, 20], [1, 10], [1, 15], [1, 20]])
    np.testing.assert_array_equal(box_grid([[0.0, 2.0]], 1), [[1.0]])
