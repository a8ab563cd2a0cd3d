"""Tests of the moving-horizon parameter estimator on the CSTR."""

from pathlib import Path

import numpy as np
import pytest

from ccm_casadi.errors import ModelError, ScenarioError
from ccm_casadi.mhe import MheSettings, MovingHorizonEstimator
from ccm_casadi.model import Model, load_model

ROOT = Path(__file__).resolve().parents[1]
TRUE_DA = np.array([1.25, 1.375])
WRONG_DA = np.array([2.50, 1.522])


@pytest.fixture(scope="module")
def cstr():
    return load_model(ROOT / "problems" / "cstr.py")


@pytest.fixture(scope="module")
def data(cstr):
    """Noise-free closed-loop-like history from x0 = (0.6, 0.01) at the true Da."""
    rng = np.random.default_rng(7)
    xs, us = [np.array([0.6, 0.01])], []
    for _ in range(40):
        # a proportional pull on the temperature plus random excitation, saturated
        u = cstr.clip_input(0.5 * (0.3 - xs[-1][1:]) + rng.uniform(-0.1, 0.1, 1))
        us.append(u)
        xs.append(np.array(cstr.step(xs[-1], u, TRUE_DA)).ravel())
    X, U = np.array(xs), np.array(us)
    assert all(cstr.contains_state(x) for x in X)
    return X, U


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
def test_non_finite_measurement_returns_previous(estimator, data, bad):
    X, U = data
    X = X[:11].copy()
    X[7, 0] = bad
    res = estimator.update(X, U[:10], WRONG_DA)
    assert not res.success and "non-finite" in res.message
    np.testing.assert_array_equal(res.estimate, WRONG_DA)
    U_bad = U[:10].copy()
    U_bad[3, 0] = bad
    res = estimator.update(data[0][:11], U_bad, WRONG_DA)
    assert not res.success
    np.testing.assert_array_equal(res.estimate, WRONG_DA)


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
    with pytest.raises(ScenarioError):
        MovingHorizonEstimator(cstr, horizon=0)
    with pytest.raises(ScenarioError):
        MovingHorizonEstimator(cstr, horizon=5, settings=MheSettings(forgetting=0.0))
    with pytest.raises(ScenarioError):
        MovingHorizonEstimator(cstr, horizon=5, settings=MheSettings(state_weights=(1.0,)))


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
