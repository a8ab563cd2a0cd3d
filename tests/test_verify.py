"""The verifier: known answers, pairs that must not be proved, NaN, soundness, workers."""

import casadi as ca
import numpy as np
import pytest
from toy_problems import face_problem

from ccm_casadi.falsify import Falsifier
from ccm_casadi.model import Model, load_model
from ccm_casadi.network import MetricNetwork
from ccm_casadi.verify import box_bounds, centre_rates, rate_problem, verify


def _linear_plant(a=0.9, u_max=0.5):
    def dynamics(x, r):
        f = ca.vertcat(a * r[0] * x[0] + 0.1 * x[1], 0.7 * x[1])
        return f, ca.vertcat(0, 1)
    return Model(dynamics=dynamics, state_box=[[-1, 1], [-1, 1]], input_box=[[-u_max, u_max]],
                 parameter_box=[[0.8, 1.1]], dt=1.0, name="linear")


def _constant_metric(M, K, l=1, n=2):
    x, r = ca.SX.sym("x", n), ca.SX.sym("r", l)
    return ca.Function("metric", [x, r], [ca.DM(M), ca.DM(K)], ["x", "r"], ["M", "K"])


def _exact_linear_rate(a, M, K, rs):
    rates = []
    for r in rs:
        A = np.array([[a * r, 0.1], [0, 0.7]])
        Phi = A + np.array([[0.0], [1.0]]) @ np.atleast_2d(K)
        L = np.linalg.cholesky(M)
        Li = np.linalg.inv(L)
        rates.append(1 - np.linalg.eigvalsh(Li @ Phi.T @ M @ Phi @ Li.T)[-1])
    return np.array(rates)


def test_linear_plant_with_constant_metric_matches_closed_form():
    M = np.array([[2.0, 0.3], [0.3, 1.0]])
    K = np.array([[-0.05, -0.4]])
    model = _linear_plant()
    res = verify(rate_problem(model, _constant_metric(M, K)), tol=1e-3, max_boxes=20_000)
    exact = _exact_linear_rate(0.9, M, K, np.linspace(0.8, 1.1, 30001)).min()
    assert res.verified_beta <= exact + 1e-12
    assert res.verified_beta >= exact - 2e-3
    assert res.falsified_worst >= exact - 1e-9
    assert res.stopped == "tolerance"


def test_broken_pair_is_not_proved():
    M = np.eye(2)
    K = np.array([[0.0, 0.6]])            # pushes the x2 mode to 1.3: not contracting
    model = _linear_plant()
    res = verify(rate_problem(model, _constant_metric(M, K)), target=0.1, max_boxes=5_000)
    assert res.proved is False
    assert res.stopped == "target refuted"
    exact = _exact_linear_rate(0.9, M, K, np.linspace(0.8, 1.1, 3001)).min()
    assert res.verified_beta <= exact


def test_successor_face_is_handled_exactly():
    model, metric = face_problem()
    res = verify(rate_problem(model, metric), tol=1e-3, max_boxes=50_000)
    assert res.verified_beta <= 0.5
    assert res.verified_beta >= 0.5 - 2e-3
    assert res.discharged > 0            # boxes whose successor leaves X
    assert res.worst_point["x"][0] == pytest.approx(0.0, abs=0.05)


def test_falsifier_finds_the_minimum_on_the_face():
    model, metric = face_problem()
    res = Falsifier(model, metric).search(np.array([[0.5, 0.1, 0.5], [0.2, -0.3, 0.1]]))
    assert res.worst_rate == pytest.approx(0.5, abs=1e-6)
    z = res.points[0]
    assert 0 <= z[0] + z[1] <= 1          # the point is in the domain


def test_nan_metric_is_never_a_proof():
    model = _linear_plant()
    x, r = ca.SX.sym("x", 2), ca.SX.sym("r", 1)
    M = ca.diag(ca.vertcat(ca.log(x[0] + 0.5), 1.0))   # NaN for x1 < −0.5
    metric = ca.Function("metric", [x, r], [M, ca.DM([[0.0, -0.4]])], ["x", "r"], ["M", "K"])
    res = verify(rate_problem(model, metric), target=0.01, max_boxes=3_000)
    assert res.verified_beta == -np.inf
    assert not res.proved


def _cstr_network_boxes(hidden, seed, count, widths, box_seed):
    """A CSTR network pair's nominal problem and ``count`` random boxes of relative ``widths``."""
    model = load_model("problems/cstr.py")
    net = MetricNetwork.for_model(model, hidden_layers=hidden)
    w = net.initial_weights(seed)
    prob = rate_problem(model, net.casadi_function(w), network=net, weights=w)
    rng = np.random.default_rng(box_seed)
    D = prob.domain_box
    lo = rng.uniform(D[:, 0], D[:, 1], (count, 5))
    hi = np.minimum(lo + (D[:, 1] - D[:, 0]) * rng.uniform(*widths, (count, 5)), D[:, 1])
    return prob, lo, hi, rng


def test_bounds_of_a_network_pair_never_exceed_sampled_rates():
    prob, lo, hi, rng = _cstr_network_boxes((6,), 1, 400, (0.002, 0.03), 0)
    out = box_bounds(prob, lo, hi)
    for _ in range(30):
        rates = centre_rates(prob, rng.uniform(lo, hi))
        ok = np.isfinite(rates)
        assert np.all(out["lower"][ok] <= rates[ok])
        assert not np.any(ok & out["empty"])


@pytest.mark.parametrize("robust", [False, True])
def test_verified_beta_is_below_every_sampled_rate(robust):
    model = load_model("problems/cstr.py")
    net = MetricNetwork.for_model(model, hidden_layers=(4,))
    w = net.initial_weights(2)
    prob = rate_problem(model, net.casadi_function(w), robust=robust, network=net, weights=w)
    res = verify(prob, tol=0.05, max_boxes=20_000)
    rng = np.random.default_rng(1)
    D = prob.domain_box
    rates = centre_rates(prob, rng.uniform(D[:, 0], D[:, 1], (20_000, D.shape[0])))
    assert res.verified_beta <= np.nanmin(rates)
    assert res.verified_beta <= res.falsified_worst


def test_robust_known_answer_with_parameter_dependent_metric():
    model = _linear_plant()
    x, r = ca.SX.sym("x", 2), ca.SX.sym("r", 1)
    M = ca.diag(ca.vertcat(1 + r[0], 1.0))
    K = ca.DM([[0.0, -0.4]])
    metric = ca.Function("metric", [x, r], [M, K], ["x", "r"], ["M", "K"])
    res = verify(rate_problem(model, metric, robust=True), tol=1e-3, max_boxes=50_000)
    grid = np.linspace(0.8, 1.1, 301)
    exact = np.inf
    for rh in grid:
        Mm = np.diag([1 + rh, 1.0])
        exact = min(exact, _exact_linear_rate(0.9, Mm, K.full(), grid).min())
    assert res.verified_beta <= exact + 1e-12
    assert res.verified_beta >= exact - 3e-3


def test_result_does_not_depend_on_the_number_of_workers():
    from ccm_casadi.engine import dask_client

    model, metric = face_problem()
    prob = rate_problem(model, metric)
    kw = dict(tol=1e-4, max_boxes=4_000, batch=256, chunk=64)
    local = verify(prob, **kw)
    results = []
    for workers in (1, 2):
        with dask_client(workers=workers) as client:
            results.append(verify(prob, client=client, **kw))
    for res in results:
        assert res.verified_beta == local.verified_beta
        assert res.falsified_worst == local.falsified_worst
        assert res.boxes == local.boxes and res.frontier == local.frontier


def test_metric_that_is_negative_at_domain_points_is_never_proved():
    """Found by review: M positive at every box centre but negative at x = −0.1."""
    def dynamics(x, r):
        return 0.004 * x - 0.5989 + 0 * r[0], ca.DM([[1.0]])
    model = Model(dynamics=dynamics, state_box=[[-0.6, 1.0]], input_box=[[-1e-4, 1e-4]],
                  parameter_box=[[0.0, 1.0]], dt=1.0, name="indefinite")
    x, r = ca.SX.sym("x", 1), ca.SX.sym("r", 1)
    M = ca.fmin(ca.fabs(x + 0.1) - 0.01, 100 * (x + 0.59))
    metric = ca.Function("metric", [x, r], [M, ca.DM([[1.496]])], ["x", "r"], ["M", "K"])
    res = verify(rate_problem(model, metric), target=0.5, max_boxes=50_000)
    assert not res.proved
    assert res.verified_beta < 0.5


def test_near_deadbeat_loop_gets_a_finite_bound():
    """Found by review: a bracket tested with no margin failed by rounding at every scale."""
    def dynamics(x, r):
        return 0.8 * x + 0.3 * x ** 2 * r[0], ca.DM([[1.0]])
    model = Model(dynamics=dynamics, state_box=[[-1, 1]], input_box=[[-0.3, 0.3]],
                  parameter_box=[[0.5, 1.5]], dt=1.0, name="deadbeat")
    x, r = ca.SX.sym("x", 1), ca.SX.sym("r", 1)
    metric = ca.Function("metric", [x, r], [ca.exp(0.5 * x) + 0.2 * ca.tanh(3 * x),
                                            -0.3 + 0.1 * x * r], ["x", "r"], ["M", "K"])
    prob = rate_problem(model, metric)
    res = verify(prob, tol=1e-3, max_boxes=60_000)
    assert np.isfinite(res.verified_beta)
    rng = np.random.default_rng(0)
    D = prob.domain_box
    rates = centre_rates(prob, rng.uniform(D[:, 0], D[:, 1], (50_000, 3)))
    assert res.verified_beta <= np.nanmin(rates)
    assert res.verified_beta <= res.falsified_worst <= res.verified_beta + 0.05


def _two_state_linear():
    """``x+ = (x1 + x2, x1 − x2)`` on ``X = [0, 1]²``: two faces that can exclude each other."""
    def dynamics(x, r):
        return ca.vertcat(x[0] + x[1] + 0 * r[0], x[0] - x[1]), ca.vertcat(0, 0)
    return Model(dynamics=dynamics, state_box=[[0, 1], [0, 1]], input_box=[[-1, 1]],
                 parameter_box=[[0, 1]], dt=1.0, name="two-faces")


def test_contraction_known_answer_on_the_face():
    model, metric = face_problem()          # x+ = x + u, X = [0, 1]
    prob = rate_problem(model, metric)
    out = box_bounds(prob, np.array([[0.0, 0.5, 0.0]]), np.array([[1.0, 1.0, 1.0]]))
    # x + u ≤ 1 with u ≥ 0.5 leaves x ≤ 0.5; u and r keep their sides
    np.testing.assert_allclose(out["lo"][0], [0.0, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(out["hi"][0], [0.5, 1.0, 1.0], atol=1e-12)
    assert out["hi"][0, 0] >= 0.5           # rounded outward, never inward
    assert out["lower"][0] <= 0.5 + 1e-12   # the minimum 0.5 at x = 0, u = 1 is kept


def test_contraction_discharges_a_box_the_hull_test_keeps():
    model = _two_state_linear()
    prob = rate_problem(model, _constant_metric(np.eye(2), np.zeros((1, 2))))
    # x1 + x2 ≤ 1 needs x1 ≤ 0.1 and x1 − x2 ≥ 0 needs x1 ≥ 0.9: no domain point,
    # though each coordinate's hull crosses a face of X
    out = box_bounds(prob, np.array([[0.0, 0.9, -1.0, 0.0]]), np.array([[1.0, 1.0, 1.0, 1.0]]))
    assert out["empty"][0]
    assert out["lower"][0] == np.inf
    # one more point of x2 makes it a box with domain points again: not discharged
    out = box_bounds(prob, np.array([[0.0, 0.0, -1.0, 0.0]]), np.array([[1.0, 1.0, 1.0, 1.0]]))
    assert not out["empty"][0]


def test_contracted_boxes_keep_every_domain_point():
    prob, lo, hi, rng = _cstr_network_boxes((4,), 3, 300, (0.05, 0.4), 4)
    out = box_bounds(prob, lo, hi)
    shrunk = np.any((out["lo"] > lo) | (out["hi"] < hi), axis=1)
    assert shrunk.sum() > 30                 # the test exercises the contractor
    assert np.all(out["lo"] >= lo) and np.all(out["hi"] <= hi)
    plant = prob.function("plant")
    X = prob.state_box
    for _ in range(20):
        Z = rng.uniform(lo, hi)
        xn = np.array(plant.map(Z.shape[0])(Z[:, :2].T, Z[:, 2:3].T, Z[:, 3:].T)[0]).T
        domain = np.all((xn >= X[:, 0] + 1e-12) & (xn <= X[:, 1] - 1e-12), axis=1)
        inside = np.all((Z >= out["lo"]) & (Z <= out["hi"]), axis=1)
        assert np.all(inside[domain])
        assert not np.any(domain & out["empty"])


def test_products_in_the_congruence_frame_enclose_the_transformed_matrices():
    from ccm_casadi.affine import Affine
    from ccm_casadi.verify import _both_sides, _congruent, _symmetric, _transpose

    rng = np.random.default_rng(8)
    N, k = 50, 3
    forms = [[Affine(rng.normal(size=N), rng.normal(size=(N, k)), rng.uniform(0, 0.1, N))
              for _ in range(2)] for _ in range(2)]
    P = rng.normal(size=(N, 2, 2))
    PA, PAP = _congruent(P, forms), _both_sides(P, forms)
    for _ in range(50):
        eps = rng.uniform(-1, 1, (N, k))
        eta = rng.uniform(-1, 1, (N, 2, 2))
        A = np.stack([np.stack([f.c + np.sum(f.G * eps, axis=1) + f.e * eta[:, i, j]
                                for j, f in enumerate(row)], axis=1)
                      for i, row in enumerate(forms)], axis=1)
        for got, want in ((PA, P @ A), (PAP, P @ A @ np.swapaxes(P, 1, 2))):
            for i in range(2):
                for j in range(2):
                    g = got[i][j]
                    at = g.c + np.sum(g.G * eps, axis=1)
                    assert np.all(np.abs(want[:, i, j] - at) <= g.e * (1 + 1e-12) + 1e-14)
    # a symmetric pair of enclosures: both entries take the narrower form
    S = _symmetric(_transpose(_congruent(P, _transpose(forms))))
    wide = [S[0][1].radius(), S[1][0].radius()]
    assert np.all(wide[0] == wide[1])
    T = _transpose(_congruent(P, _transpose(forms)))
    assert np.all(wide[0] == np.minimum(T[0][1].radius(), T[1][0].radius()))


def test_a_metric_given_unsymmetric_is_bounded_by_its_symmetric_part():
    """δᵀ M δ sees only (M + Mᵀ)/2: an unsymmetric M gets the bound of its symmetric part."""
    model = _linear_plant()
    K = np.array([[-0.05, -0.4]])
    sym = np.array([[2.0, 0.3], [0.3, 1.0]])
    skew = np.array([[2.0, 1.3], [-0.7, 1.0]])          # the same symmetric part
    D = rate_problem(model, _constant_metric(sym, K)).domain_box
    lo, hi = D[:, 0][None] + 0.3 * (D[:, 1] - D[:, 0]), D[:, 0][None] + 0.4 * (D[:, 1] - D[:, 0])
    a = box_bounds(rate_problem(model, _constant_metric(sym, K)), lo, hi)["lower"]
    b = box_bounds(rate_problem(model, _constant_metric(skew, K)), lo, hi)["lower"]
    assert np.isfinite(a[0]) and b[0] == pytest.approx(a[0], abs=1e-9)


def _skew_metric(c, k2):
    """``M = [[1, 2c x₂], [0, 1]]``, ``K = [[0, k2]]``: (M + Mᵀ)/2 is indefinite at |x₂| > 1/c."""
    x, r = ca.SX.sym("x", 2), ca.SX.sym("r", 1)
    M = ca.SX.eye(2)
    M[0, 1] = 2 * c * x[1]
    return ca.Function("metric", [x, r], [M, ca.DM([[0.0, k2]])], ["x", "r"], ["M", "K"])


def test_an_unsymmetric_metric_indefinite_at_the_successor_gets_no_bound():
    """Found by an audit: the proof of M(x+) ≻ 0 read only M's lower triangle.

    In this box every successor has ``x₂+ ≈ 0.93``, where the symmetric part of
    ``M(x+)`` has the eigenvalue 1 − 2.4·0.93/2 < 0 (rate −inf at every point);
    the box was given the bound 0.0538 before.
    """
    problem = rate_problem(_linear_plant(u_max=1.0), _skew_metric(1.2, -0.4))
    lo, hi = np.array([[0.0, -0.1, -0.93, 0.9]]), np.array([[0.01, 0.1, 0.93, 0.91]])
    z = np.array([[0.005, 0.05, 0.9, 0.905]])  # in the box, x+ = (0.009, 0.935) ∈ X
    assert centre_rates(problem, z)[0] == -np.inf
    out = box_bounds(problem, lo, hi)
    assert not out["empty"][0] and out["lower"][0] == -np.inf


def test_an_unsymmetric_metric_indefinite_only_at_successors_is_never_proved():
    """States with |x₂| > 0.95 are reached as successors only: M(x) is fine, M(x+) is not."""
    model = Model(dynamics=lambda x, r: (ca.vertcat(0.5 * r[0] * x[0], 2.0 * x[1]),
                                         ca.vertcat(0, 1)),
                  state_box=[[-1, 1], [-1, 1]], input_box=[[-0.1, 0.1]],
                  parameter_box=[[0.8, 1.1]], dt=1.0, name="expanding")
    res = verify(rate_problem(model, _skew_metric(1.05, -1.9)), target=0.3, max_boxes=20_000,
                 initial_split=1)  # one initial box: no centre happens to land on a bad point
    assert not res.proved and res.verified_beta < 0.3


def test_share_of_the_successor_hull_inside_the_state_box():
    from ccm_casadi.affine import Affine
    from ccm_casadi.verify import _kept_share

    model, metric = face_problem()          # X = [0, 1]
    prob = rate_problem(model, metric)
    lo, hi = np.array([[0.5], [-1.0], [0.2], [2.0]]), np.array([[1.5], [3.0], [0.8], [2.0]])
    xn = Affine.from_box(lo, hi, [0], 1)
    share = _kept_share(prob, xn)
    # half, a quarter, all and none of the hull inside X
    np.testing.assert_allclose(share, [0.5, 0.25, 1.0, 0.0], atol=1e-12)
    # and the bound of a box on the face does not depend on whether the whole-box bound
    # is tried (here the lifted one is exact): both are sound, the larger is kept
    out = box_bounds(prob, np.array([[0.0, 0.5, 0.0]]), np.array([[1.0, 1.0, 1.0]]))
    assert out["lower"][0] <= 0.5 + 1e-12


def test_lowest_boxes_are_the_frontier_below_the_goal_lowest_first():
    model, metric = face_problem()
    res = verify(rate_problem(model, metric), target=0.52, max_boxes=3_000, keep_lowest=20)
    low = res.lowest
    assert res.proved is False and 1 <= low["lower"].size <= 20
    assert low["lower"][0] == res.verified_beta               # the lowest box first
    assert np.all(np.diff(low["lower"]) >= 0) and np.all(low["lower"] < 0.52)
    assert np.all(low["lo"] <= low["hi"])
    assert verify(rate_problem(model, metric), target=0.3, max_boxes=3_000).lowest == {}


def _families(C2, CG=None, NG=None):
    """Affine families ``N = I + NG ε``, ``C = C2 + CG ε`` with no error radii."""
    C2 = np.asarray(C2, float)
    k = 1 if CG is None else CG.shape[-1]
    CG = np.zeros(C2.shape + (k,)) if CG is None else CG
    NG = np.zeros(C2.shape + (k,)) if NG is None else NG
    N2 = np.broadcast_to(np.eye(C2.shape[-1]), C2.shape).copy()
    return N2, NG, np.zeros_like(C2), C2, CG, np.zeros_like(C2)


@pytest.mark.parametrize("n", [2, 3])
def test_a_top_the_test_refuses_is_widened_and_only_confirmed_tops_are_kept(n):
    """Known answers: N = I and C = diag(λ) have λ_max(C, N) = max λ."""
    from ccm_casadi.verify import _confirmed_top, _positivity_test
    lam = np.array([1.0, 100.0, 1.0, 1.0, 5.0])
    forms = _families([np.diag([v] + [0.0] * (n - 1)) for v in lam])
    t_lo = np.array([0.25, 0.0, 0.0, 0.0, 0.0])
    t_hi = np.array([0.5, 0.5, 0.5, 1.5, 0.5])
    finite = np.array([True, True, False, True, True])   # box 2: nothing may be claimed
    top, widened = _confirmed_top(t_lo, t_hi, finite, _positivity_test(*forms), forms)
    assert top[0] == 1.25                # 0.25 + 4 · 0.25: refused at 0.5, confirmed
    assert np.isinf(top[1])              # 2, 8, 32 are all below 100
    assert np.isinf(top[2])
    assert top[3] == 1.5                 # confirmed as it is: not widened
    assert top[4] == 8.0                 # 2 is refused, 8 = 16 · 0.5 is confirmed
    np.testing.assert_array_equal(widened, [True, False, False, False, True])


@pytest.mark.parametrize("n", [2, 3])
def test_widened_tops_bound_every_member_of_the_families(n):
    """Soundness: a confirmed top is above λ_max(C, N) at sampled members and vertices."""
    from ccm_casadi.verify import _confirmed_top, _positivity_test
    rng = np.random.default_rng(n)
    B, k = 200, 2
    A = rng.normal(size=(B, n, n))
    C2 = A @ np.swapaxes(A, 1, 2)
    CG = rng.normal(scale=0.3, size=(B, n, n, k))
    CG = 0.5 * (CG + np.swapaxes(CG, 1, 2))
    NG = rng.normal(scale=0.05, size=(B, n, n, k))
    NG = 0.5 * (NG + np.swapaxes(NG, 1, 2))
    forms = _families(C2, CG, NG)
    centre = np.linalg.eigvalsh(C2)[:, -1]       # the centre's eigenvalue: too low a top
    # from a bracket of 0.5 % of it the tries are 1.015, 1.075 and 1.315 times the centre's
    # eigenvalue: a top is confirmed close above the family's maximum or not at all
    top, widened = _confirmed_top(0.995 * centre, centre, np.ones(B, bool),
                                  _positivity_test(*forms), forms)
    assert widened.sum() > B // 4 and np.isinf(top).sum() > B // 10   # both outcomes occur
    members = [rng.uniform(-1, 1, k) for _ in range(64)] + [
        np.array(v, float) - 1.0 for v in np.ndindex(*(3,) * k)]   # and the grid -1, 0, 1
    worst = np.full(B, -np.inf)
    for e in members:
        C = C2 + CG @ e
        N = np.eye(n) + NG @ e
        Li = np.linalg.inv(np.linalg.cholesky(N))
        worst = np.maximum(worst, np.linalg.eigvalsh(Li @ C @ np.swapaxes(Li, 1, 2))[:, -1])
    ok = np.isfinite(top)
    assert np.all(worst[ok] < top[ok])
