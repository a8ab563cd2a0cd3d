"""Loewner-order bounds of the metric network: sound at sampled points, exact where L = 0."""

import numpy as np
import pytest

from ccm_casadi.affine import Affine
from ccm_casadi.model import load_model
from ccm_casadi.network import MetricNetwork
from ccm_casadi.network_bounds import NetworkProgram
from ccm_casadi.verify import box_bounds, centre_rates, rate_problem


def _matrix(forms, idx, n=2):
    """Column-major forms -> (N, n, n) centres, (N, n, n, k) generators, (N, n, n) errors."""
    c = np.stack([forms[j].c[idx] for j in range(n * n)], axis=1).reshape(-1, n, n)
    G = np.stack([forms[j].G[idx] for j in range(n * n)], axis=1)
    e = np.stack([forms[j].e[idx] for j in range(n * n)], axis=1).reshape(-1, n, n)
    return c.transpose(0, 2, 1), G.reshape(len(idx), n, n, -1).transpose(0, 2, 1, 3), \
        e.transpose(0, 2, 1)


@pytest.mark.parametrize("scale", [0.05, 1.0, 3.0])
def test_loewner_bounds_hold_at_sampled_points(scale):
    model = load_model("problems/cstr.py")
    net = MetricNetwork.for_model(model, hidden_layers=(6, 5))
    w = net.initial_weights(4) * scale
    program = NetworkProgram.from_network(net, w)
    rng = np.random.default_rng(2)
    D = np.vstack([model.state_box, model.parameter_box])
    N = 200
    lo = rng.uniform(D[:, 0], D[:, 1] - 0.1, (N, 4))
    hi = lo + rng.uniform(0.002, 0.1, (N, 4))
    k = 4 + program.n_outputs
    z = Affine.from_box(lo, hi, range(4), k)
    lows, upper, _ = program(z[:2], z[2:], fresh=list(range(4, k)), loewner=(1.0, 0.5, 0.0))
    weights = rng.uniform(0.0, 3.0, (N, 2)) ** 3      # any weights: the bound stays sound
    ups = [upper.forms(), upper.forms(weights)]
    f = net.casadi_function(w).map(N)
    for _ in range(20):
        Z = rng.uniform(lo, hi)
        eps = (Z - 0.5 * (lo + hi)) / (0.5 * (hi - lo))
        M = np.array(f(Z[:, :2].T, Z[:, 2:].T)[0]).reshape(2, N, 2).transpose(1, 0, 2)
        for forms, sign in [(low, 1.0) for low in lows[:]] + [(up, -1.0) for up in ups]:
            c, G, e = _matrix(forms, np.arange(N))
            at = c + np.einsum("nijk,nk->nij", G[..., :4], eps)
            # the fresh symbols and the errors are unknown within their radii
            rest = np.sum(np.abs(G[..., 4:]), axis=-1) + e
            spread = np.sqrt(np.sum(rest ** 2, axis=(1, 2))) + 1e-12
            gap = np.linalg.eigvalsh(sign * (M - at))[:, 0]
            assert np.all(gap >= -spread)


def test_floor_metric_gets_exact_bounds_and_zero_floor_is_not_positive():
    model = load_model("problems/cstr.py")
    net = MetricNetwork.for_model(model, hidden_layers=(4,))
    w = net.initial_weights(0)
    w[-(net.sizes[-1] * (net.sizes[-2] + 1)):] = 0.0       # last layer zero: L ≡ 0, M ≡ m I
    program = NetworkProgram.from_network(net, w)
    D = np.vstack([model.state_box, model.parameter_box])
    z = Affine.from_box(D[:, 0][None], D[:, 1][None], range(4), 4 + program.n_outputs)
    lows, upper, _ = program(z[:2], z[2:], fresh=list(range(4, 4 + program.n_outputs)),
                          loewner=(1.0,))
    for forms in (lows[0], upper.forms(), upper.forms(np.ones((1, 2)))):
        assert abs(forms[0].c[0] - net.m_floor) < 1e-12 and forms[0].radius()[0] < 1e-12
        assert forms[1].radius()[0] < 1e-12
    with pytest.raises(ValueError, match="multiple of 1/256"):
        program(z[:2], z[2:], fresh=list(range(4, 4 + program.n_outputs)), loewner=(0.3,))
    # with m = 0 the same network is M ≡ 0: nothing may be proved
    zero = MetricNetwork.for_model(model, hidden_layers=(4,), m_floor=0.0)
    prob = rate_problem(model, zero.casadi_function(w), network=zero, weights=w)
    Dz = prob.domain_box
    out = box_bounds(prob, Dz[:, 0][None] + 0.4 * (Dz[:, 1] - Dz[:, 0]),
                     Dz[:, 0][None] + 0.41 * (Dz[:, 1] - Dz[:, 0]))
    assert out["lower"][0] == -np.inf


def test_box_on_the_face_keeps_the_correlation_of_the_coordinates_inside():
    """A box whose successor crosses x2+ = min X2 only: x1+ keeps its correlation with x1.

    The metric is steep in x1, so lifting x1+ onto a symbol of its own (what
    the verifier did before) loses about 4·h on a box of relative half-width h.
    """
    import casadi as ca

    model = load_model("problems/cstr.py")
    xs, rs = ca.SX.sym("x", 2), ca.SX.sym("r", 2)
    metric = ca.Function("metric", [xs, rs], [ca.diag(ca.vertcat(ca.exp(3 * xs[0]), 1.0)),
                                              ca.horzcat(0.0, -0.3)], ["x", "r"], ["M", "K"])
    prob = rate_problem(model, metric)
    D = prob.domain_box
    x, r = np.array([0.9, -0.08]), np.array([1.2, 3.0])
    f = prob.function("plant")
    x2_next = lambda u: float(f(x, u, r)[0][1])  # noqa: E731
    u0, u1 = D[2, 0], D[2, 1]
    for _ in range(60):                  # bisection: the input that puts x2+ on its face
        um = 0.5 * (u0 + u1)
        if (x2_next(um) < D[1, 0]) == (x2_next(u0) < D[1, 0]):
            u0 = um
        else:
            u1 = um
    zc = np.concatenate([x, [0.5 * (u0 + u1)], r])
    assert abs(x2_next(zc[2]) - D[1, 0]) < 1e-9
    rng = np.random.default_rng(3)
    for h in (1e-3, 1e-2):
        half = h * (D[:, 1] - D[:, 0])
        lo, hi = zc - half, zc + half
        out = box_bounds(prob, lo[None], hi[None])
        rates = centre_rates(prob, rng.uniform(lo, hi, (4000, 5)))
        assert np.isfinite(rates).sum() > 100
        sampled = np.nanmin(rates)
        assert sampled - h <= out["lower"][0] <= sampled


def test_square_norm_bound_covers_every_matrix_within_the_radii():
    from ccm_casadi.network_bounds import _square_norm_bound

    rng = np.random.default_rng(7)
    B = 2000
    R = [[rng.uniform(0, 1, B), 0.0], [rng.uniform(0, 1, B), rng.uniform(0, 1, B)]]
    sigma2 = _square_norm_bound(R)
    frob = R[0][0] ** 2 + R[1][0] ** 2 + R[1][1] ** 2
    assert np.all(sigma2 <= frob * (1 + 1e-12))
    for _ in range(20):   # the corners |A| = R hold the maximum; random signs and inner points
        s = rng.choice([-1.0, 1.0], (3, B)) * rng.uniform(0.5, 1.0, (3, B)) ** 0.1
        A = np.zeros((B, 2, 2))
        A[:, 0, 0], A[:, 1, 0], A[:, 1, 1] = s[0] * R[0][0], s[1] * R[1][0], s[2] * R[1][1]
        lam = np.linalg.eigvalsh(A @ np.swapaxes(A, 1, 2))[:, -1]
        assert np.all(lam <= sigma2)
    # known answer: R = r I gives ‖R‖₂² = r², half the Frobenius bound (the root of a
    # vanishing discriminant is rounded up to about √u of τ)
    r = np.array([0.3])
    assert _square_norm_bound([[r, 0.0], [np.zeros(1), r]])[0] == pytest.approx(0.09, rel=1e-6)


def test_weighted_diagonal_bound_covers_every_matrix_within_the_radii():
    from ccm_casadi.network_bounds import _square_norm_bound, _weighted_diagonal_bound

    rng = np.random.default_rng(11)
    B = 2000
    R = [[rng.uniform(0, 1, B), 0.0], [rng.uniform(0, 1, B), rng.uniform(0, 1, B)]]
    w = rng.uniform(0.0, 2.0, (B, 2)) ** 4               # includes tiny weights
    D = _weighted_diagonal_bound(R, w)
    for _ in range(20):
        s = rng.choice([-1.0, 1.0], (3, B)) * rng.uniform(0.5, 1.0, (3, B)) ** 0.1
        A = np.zeros((B, 2, 2))
        A[:, 0, 0], A[:, 1, 0], A[:, 1, 1] = s[0] * R[0][0], s[1] * R[1][0], s[2] * R[1][1]
        gap = np.stack(D, axis=1)[:, :, None] * np.eye(2) - A @ np.swapaxes(A, 1, 2)
        assert np.all(np.linalg.eigvalsh(gap)[:, 0] >= -1e-15)
    # known answers: the Perron vector of R Rᵀ gives the isotropic ‖R‖₂²; without coupling
    # (R₁₀ = 0) the bound is the exact diagonal whatever the weights
    r = [[np.array([0.3]), 0.0], [np.array([0.4]), np.array([0.5])]]
    G = np.array([[0.09, 0.12], [0.12, 0.41]])
    lam, vec = np.linalg.eigh(G)
    perron = _weighted_diagonal_bound(r, np.abs(vec[:, -1])[None])
    sigma2 = _square_norm_bound(r)[0]
    assert perron[0][0] == pytest.approx(sigma2, rel=1e-9)
    assert perron[1][0] == pytest.approx(sigma2, rel=1e-9)
    free = _weighted_diagonal_bound([[np.array([0.3]), 0.0], [np.zeros(1), np.array([0.5])]],
                                    np.array([[1.0, 7.0]]))
    assert free[0][0] == pytest.approx(0.09, rel=1e-12)
    assert free[1][0] == pytest.approx(0.25, rel=1e-12)


def test_upper_bound_follows_the_costs_and_never_exceeds_the_isotropic_one_in_them():
    model = load_model("problems/cstr.py")
    net = MetricNetwork.for_model(model, hidden_layers=(6, 5))
    w = net.initial_weights(4)
    program = NetworkProgram.from_network(net, w)
    rng = np.random.default_rng(5)
    D = np.vstack([model.state_box, model.parameter_box])
    N = 100
    lo = rng.uniform(D[:, 0], D[:, 1] - 0.3, (N, 4))
    z = Affine.from_box(lo, lo + 0.3, range(4), 4 + program.n_outputs)
    _, upper, _ = program(z[:2], z[2:], fresh=list(range(4, 4 + program.n_outputs)),
                          loewner=(1.0,))
    iso = upper.forms()
    for alpha in (np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([1.0, 10.0])):
        shaped = upper.forms(np.tile(alpha, (N, 1)))
        added = np.stack([shaped[0].c - iso[0].c, shaped[3].c - iso[3].c], axis=1)
        assert np.all(added @ alpha <= 1e-12)         # never costs more than σ² I
        assert np.all(shaped[1].c == iso[1].c)        # off-diagonal entries are untouched
    # all the cost on one entry: the other one carries the remainder instead
    shaped = upper.forms(np.tile([1.0, 0.0], (N, 1)))
    assert np.mean(shaped[0].c < iso[0].c) > 0.9


def test_error_symbols_must_be_unused():
    model = load_model("problems/cstr.py")
    net = MetricNetwork.for_model(model, hidden_layers=(4,))
    program = NetworkProgram.from_network(net, net.initial_weights(0))
    D = np.vstack([model.state_box, model.parameter_box])
    k = 4 + program.n_outputs
    z = Affine.from_box(D[:, 0][None], D[:, 1][None], range(4), k)
    with pytest.raises(ValueError, match="already in use"):
        program(z[:2], z[2:], fresh=list(range(3, 3 + program.n_outputs)))
    with pytest.raises(ValueError, match="unused noise symbols"):
        program(z[:2], z[2:], fresh=list(range(4, k - 1)))
