"""Tests of the moving-horizon parameter estimator on the CSTR."""

from pathlib import Path

import numpy as np
import pytest

from ccm_casadi.errors import ConfigError, ModelError
from ccm_casadi.mhe import MheSettings, MovingHorizonEstimator
from ccm_casadi.model import Model, load_model

ROOT = Path(__file__).resolve().parents[1]
TRUE_DA = np.array([1.25, 1.375])
WRONG_DA = np.array([2.50, 1.522])


@pytest.fixture(scope="module")
def cstr():
    return load_model(ROOT / "problems" / "cstr.py")


def _history(cstr, steps):
    """Noise-free closed-loop-like history from x0 = (0.6, 0.01) at the true Da."""
    rng = np.random.default_rng(7)
    xs, us = [np.array([0.6, 0.01])], []
    for _ in range(steps):
        # a proportional pull on the temperature plus random excitation, saturated
        u = cstr.clip_input(0.5 * (0.3 - xs[-1][1:]) + rng.uniform(-0.1, 0.1, 1))
        us.append(u)
        xs.append(np.array(cstr.step(xs[-1], u, TRUE_DA)).ravel())
    X, U = np.array(xs), np.array(us)
    assert all(cstr.contains_state(x) for x in X)
    return X, U


@pytest.fixture(scope="module")
def data(cstr):
    return _history(cstr, 40)


@pytest.fixture(scope="module")
def estimator(cstr):
    return MovingHorizonEstimator(cstr, horizon=10)


def test_recovers_true_parameter(estimator, data):
    X, U = data
    prev = WRONG_DA.copy()
    for k in range(2, X.shape[0]):
        res = estimator.update(X[:k + 1], U[:k], prev)
        assert res.success, res.message
        assert np.max(np.abs(res.estimate / TRUE_DA - 1.0)) < 1e-6
        assert res.steps == min(k, 10) and res.iterations > 0 and res.seconds > 0
        prev = res.estimate


def test_fewer_points_than_horizon(cstr, data):
    X, U = data
    est = MovingHorizonEstimator(cstr, horizon=25)
    for k in (1, 3):
        res = est.update(X[:k + 1], U[:k], WRONG_DA)
        assert res.success and res.steps == k
        assert np.max(np.abs(res.estimate / TRUE_DA - 1.0)) < 1e-6


def test_truth_outside_box_clips_to_bound(cstr, data):
    X, U = data
    box = cstr.parameter_box.copy()
    box[0, 0] = 1.30  # the true Da1 = 1.25 is now below the box
    shifted = Model(dynamics=cstr.dynamics, state_box=cstr.state_box,
                    input_box=cstr.input_box, parameter_box=box, dt=cstr.dt, name="cstr-shifted")
    est = MovingHorizonEstimator(shifted, horizon=10)
    res = est.update(X[:21], U[:20], np.array([2.5, 1.522]))
    assert res.success
    assert shifted.contains_parameter(res.estimate)
    assert res.estimate[0] == pytest.approx(1.30, abs=1e-8)
    assert res.estimate[1] == pytest.approx(TRUE_DA[1], rel=1e-6)  # Da2 is decoupled


def test_forced_failure_returns_previous(cstr, data):
    X, U = data
    est = MovingHorizonEstimator(cstr, horizon=10, settings=MheSettings(max_iter=0))
    res = est.update(X[:11], U[:10], WRONG_DA)
    assert not res.success
    np.testing.assert_array_equal(res.estimate, WRONG_DA)
    assert "Maximum_Iterations_Exceeded" in res.message


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_sample_in_the_window_is_skipped(cstr, estimator, data, bad):
    """Found by a review: one bad sensor sample stopped the estimator for a whole horizon."""
    X, U = data
    X = X[:11].copy()
    X[7, 0] = bad  # residuals 6 and 7 read it: weight 0, the other 8 estimate
    res = estimator.update(X, U[:10], WRONG_DA)
    assert res.success, res.message
    assert np.max(np.abs(res.estimate / TRUE_DA - 1.0)) < 1e-6
    U_bad = U[:10].copy()
    U_bad[3, 0] = bad  # residual 3 reads it
    res = estimator.update(data[0][:11], U_bad, WRONG_DA)
    assert res.success and np.max(np.abs(res.estimate / TRUE_DA - 1.0)) < 1e-6
    few = MovingHorizonEstimator(cstr, 10, MheSettings(min_steps=9))
    res = few.update(X, U[:10], WRONG_DA)  # 8 usable residuals < 9
    assert not res.success and "8 usable measured steps" in res.message
    np.testing.assert_array_equal(res.estimate, WRONG_DA)
    # output error simulates through the inputs: a non-finite one is refused
    output = MovingHorizonEstimator(cstr, 10, MheSettings(output_error=True))
    res = output.update(data[0][:11], U_bad, WRONG_DA)
    assert not res.success and "non-finite input" in res.message
    np.testing.assert_array_equal(res.estimate, WRONG_DA)
    first_bad = data[0][:11].copy()
    first_bad[0, :] = bad  # the window's first state: the window starts one step later
    res = output.update(first_bad, U[:10], WRONG_DA)
    assert res.success and res.steps == 9
    assert np.max(np.abs(res.estimate / TRUE_DA - 1.0)) < 1e-6


def test_non_finite_sample_outside_window_is_ignored(estimator, data):
    X, U = data
    X = X[:31].copy()
    X[2, 1] = np.nan  # older than the last 10 steps
    res = estimator.update(X, U[:30], WRONG_DA)
    assert res.success
    assert np.max(np.abs(res.estimate / TRUE_DA - 1.0)) < 1e-6


def test_bad_data_shapes_and_no_data(estimator, data):
    X, U = data
    res = estimator.update(X[:5], U[:5], WRONG_DA)  # one state too few
    assert not res.success and "not (k+1" in res.message
    res = estimator.update(X[:1], U[:0], WRONG_DA)
    assert not res.success and res.steps == 0
    np.testing.assert_array_equal(res.estimate, WRONG_DA)
    with pytest.raises(ModelError):
        estimator.update(X[:5], U[:4], [1.0])


def test_invalid_settings_rejected(cstr):
    with pytest.raises(ConfigError, match="horizon"):
        MovingHorizonEstimator(cstr, horizon=0)
    with pytest.raises(ConfigError, match="forgetting"):
        MheSettings(forgetting=0.0)
    with pytest.raises(ConfigError, match="state_weights"):
        MovingHorizonEstimator(cstr, horizon=5, settings=MheSettings(state_weights=(1.0,)))
    with pytest.raises(ConfigError, match="min_steps"):
        MovingHorizonEstimator(cstr, horizon=5, settings=MheSettings(min_steps=6))


@pytest.mark.parametrize("kwargs, name", [
    ({"prior_weight": -1.0}, "prior_weight"), ({"prior_weight": np.nan}, "prior_weight"),
    ({"forgetting": 1.5}, "forgetting"), ({"min_steps": 0}, "min_steps"),
    ({"max_iter": -1}, "max_iter"), ({"max_iter": 2.5}, "max_iter"), ({"tol": 0.0}, "tol"),
    ({"acceptable_tol": "small"}, "acceptable_tol"), ({"print_level": 99}, "print_level"),
    ({"output_error": "yes"}, "output_error"), ({"ipopt_options": None}, "ipopt_options"),
    ({"solver": "sqp"}, "solver"), ({"newton_max_iter": 0}, "newton_max_iter"),
])
def test_bad_settings_raise_config_error(kwargs, name):
    with pytest.raises(ConfigError, match=f"MheSettings.{name}"):
        MheSettings(**kwargs)


def test_output_error_form_recovers_the_parameter(cstr, data):
    X, U = data
    est = MovingHorizonEstimator(cstr, horizon=10, settings=MheSettings(output_error=True))
    for k in (1, 4, 20, 40):
        res = est.update(X[:k + 1], U[:k], WRONG_DA)
        assert res.success, res.message
        assert np.max(np.abs(res.estimate / TRUE_DA - 1.0)) < 1e-6


def test_output_error_form_is_less_biased_by_measurement_noise(cstr, data):
    X, U = data
    noisy = X + np.random.default_rng(3).normal(0.0, [0.01, 0.012], X.shape)
    errors = {}
    for output_error in (False, True):
        est = MovingHorizonEstimator(cstr, horizon=40,
                                     settings=MheSettings(output_error=output_error))
        res = est.update(noisy, U, WRONG_DA)
        assert res.success, res.message
        errors[output_error] = np.max(np.abs(res.estimate / TRUE_DA - 1.0))
    assert errors[True] < errors[False]


@pytest.fixture(scope="module")
def long_noisy(cstr):
    """A 120-step excited history at the true Da and its measurements with 1 % noise."""
    X, U = _history(cstr, 120)
    Y = X + np.random.default_rng(3).normal(0.0, [0.01, 0.012], X.shape)
    return X, Y, U


def _run_sequentially(estimator, Y, U, until=None):
    prev = WRONG_DA.copy()
    for k in range(1, (until or U.shape[0]) + 1):
        res = estimator.update(Y[:k + 1], U[:k], prev)
        assert res.success, (k, res.message)
        prev = res.estimate
    return prev


def test_arrival_cost_approaches_the_full_information_estimate(cstr, long_noisy):
    _, Y, U = long_noisy
    full = MovingHorizonEstimator(cstr, horizon=120, settings=MheSettings(output_error=True))
    reference = full.update(Y, U, WRONG_DA).estimate
    window = _run_sequentially(
        MovingHorizonEstimator(cstr, 20, MheSettings(output_error=True)), Y, U)
    arrival = _run_sequentially(
        MovingHorizonEstimator(cstr, 20, MheSettings(output_error=True, arrival_cost=True)),
        Y, U)
    gap_window = np.max(np.abs(window - reference) / TRUE_DA)
    gap_arrival = np.max(np.abs(arrival - reference) / TRUE_DA)
    assert gap_arrival < 0.01 and gap_arrival < 0.25 * gap_window, (gap_arrival, gap_window)


def test_arrival_cost_is_exact_on_noise_free_data(cstr, long_noisy):
    X, _, U = long_noisy
    est = MovingHorizonEstimator(cstr, 10, MheSettings(output_error=True, arrival_cost=True))
    assert np.max(np.abs(_run_sequentially(est, X, U) / TRUE_DA - 1.0)) < 1e-6


def test_arrival_cost_restarts_on_a_different_history(cstr, long_noisy):
    X, Y, U = long_noisy
    settings = MheSettings(output_error=True, arrival_cost=True)
    used = MovingHorizonEstimator(cstr, 10, settings)
    _run_sequentially(used, Y, U, until=60)
    fresh = MovingHorizonEstimator(cstr, 10, settings)
    # a new run (noise-free history) after the noisy one: summarised from scratch
    a = used.update(X[:41], U[:40], WRONG_DA)
    b = fresh.update(X[:41], U[:40], WRONG_DA)
    assert a.success and b.success
    np.testing.assert_array_equal(a.estimate, b.estimate)
    used.reset()
    np.testing.assert_array_equal(used.update(X[:41], U[:40], WRONG_DA).estimate, b.estimate)


def test_arrival_cost_and_window_skip_a_non_finite_measurement(cstr, long_noisy):
    X, _, U = long_noisy
    X = X.copy()
    X[5, 0] = np.nan
    est = MovingHorizonEstimator(cstr, 10, MheSettings(output_error=True, arrival_cost=True))
    prev = WRONG_DA.copy()
    for k in range(1, 41):
        res = est.update(X[:k + 1], U[:k], prev)  # a window holding the bad sample skips it
        assert res.success, (k, res.message)
        prev = res.estimate
    assert np.max(np.abs(prev / TRUE_DA - 1.0)) < 1e-6


@pytest.mark.parametrize("kwargs", [
    {"arrival_cost": True},  # needs the output-error form
    {"output_error": True, "arrival_cost": True, "forgetting": 0.9},
    {"output_error": True, "arrival_cost": True, "arrival_state_noise": 0.0},
])
def test_arrival_cost_settings_are_checked(kwargs):
    with pytest.raises(ConfigError):
        MheSettings(**kwargs)


def test_cramer_rao_bound_matches_the_spread_of_the_full_information_estimate(cstr, data):
    from ccm_casadi.mhe import cramer_rao_bound
    X, U = data
    std = np.array([0.01, 0.012])
    bound = cramer_rao_bound(cstr, X[0], U, TRUE_DA, std)
    np.testing.assert_allclose(cramer_rao_bound(cstr, X[0], U, TRUE_DA, 0.5 * std), bound / 4)
    est = MovingHorizonEstimator(cstr, horizon=40, settings=MheSettings(output_error=True))
    rng = np.random.default_rng(11)
    errors = []
    for _ in range(40):
        res = est.update(X + rng.normal(0.0, std, X.shape), U, TRUE_DA)
        assert res.success
        errors.append(res.estimate - TRUE_DA)
    spread = np.sqrt(np.mean(np.square(errors), axis=0))
    ratio = spread / np.sqrt(np.diag(bound))
    assert np.all((ratio > 0.6) & (ratio < 1.5)), ratio


def test_cramer_rao_bound_refuses_data_that_do_not_determine_the_parameter(cstr, data):
    from ccm_casadi.mhe import cramer_rao_bound
    X, U = data
    with pytest.raises(ModelError, match="singular"):
        cramer_rao_bound(cstr, X[0], U[:0], TRUE_DA, [0.01, 0.012])
    with pytest.raises(ModelError, match="positive"):
        cramer_rao_bound(cstr, X[0], U, TRUE_DA, [0.0, 0.012])


@pytest.mark.parametrize("forgetting", [1.0, 0.5])
def test_the_output_error_first_state_is_weighted_by_its_age(cstr, forgetting):
    """Found by a review: the window's oldest measurement had the newest one's weight."""
    import casadi as ca

    from ccm_casadi.mhe import _window_objective

    N, k = 6, 4
    s = MheSettings(output_error=True, forgetting=forgetting, prior_weight=0.0)
    scale, lo = np.ones(2), cstr.parameter_box[:, 0]
    width = cstr.parameter_box[:, 1] - lo
    decision, p, objective = _window_objective(cstr, N, s, scale, lo, width)
    f = ca.Function("f", [decision, p], [objective])
    rng = np.random.default_rng(0)
    X, U = rng.uniform(0.2, 0.9, (N + 1, 2)), rng.uniform(-1, 1, (N, 1))
    w = forgetting ** np.arange(N - 1, -1, -1.0)
    w[:N - k] = 0.0
    start = np.r_[np.ones(N - k + 1), np.zeros(k)]
    z, xi = np.full(2, 0.5), X[N - k].copy()

    def value(first):
        Xe = X.copy()
        Xe[N - k] = first  # read by the first-state term alone
        prm = np.concatenate([Xe.reshape(-1), U.reshape(-1), w, z, start, np.zeros(4),
                              np.zeros(16)])
        return float(f(np.concatenate([z, xi]), prm))

    added = value(xi + [0.1, 0.0]) - value(xi)
    assert added == pytest.approx(forgetting ** k * 0.01 / w.sum(), rel=1e-9)


def test_a_one_state_plant_takes_its_states_as_a_plain_vector():
    """Found by a review: 1-D inputs were taken for m = 1, 1-D states for n = 1 were not."""
    import casadi as ca

    plant = Model(lambda x, r: (0.9 * x + 0.1 * r[0], ca.DM.ones(1, 1) * 0.1), [[-2, 2]],
                  [[-1, 1]], [[0.0, 2.0]], 1.0, name="scalar")
    u = np.sin(np.arange(8.0))
    x = [0.0]
    for v in u:
        x.append(0.9 * x[-1] + 0.1 * 1.3 + 0.1 * v)
    res = MovingHorizonEstimator(plant, 8).step(np.array(x), u, [0.5])
    assert res.success and res.estimate[0] == pytest.approx(1.3, abs=1e-6)
