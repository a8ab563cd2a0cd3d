"""Tests of the adaptive closed loop (ccm_casadi.closed_loop) on the CSTR.

The controllers use common-metric pairs (ccm_casadi.common_metric): certified in
about a second, a constant one (the geodesic is the straight line) and an
affine one ``W(x)`` (the geodesic is curved, so a failed solve really falls back).
"""

import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ccm_casadi.closed_loop import simulate, simulate_scenario
from ccm_casadi.common_metric import CommonMetricSettings, common_metric, state_line
from ccm_casadi.errors import ConfigError
from ccm_casadi.geodesic import GeodesicController, GeodesicSettings
from ccm_casadi.mhe import HeldEstimate, MheSettings
from ccm_casadi.reference import ReferenceGenerator, ReferenceResult
from ccm_casadi.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
TRUE_DA = np.array([1.25, 1.375])
SETPOINT = np.array([0.936, 0.2])

SCENARIO = """\
model = "cstr"
[plant]
parameter = [1.25, 1.375]
[estimator]
initial_estimate = [2.50, 1.522]
start_step = 2
horizon = 10
[simulation]
steps = 60
x0 = [0.6, 0.01]
setpoints = [{ step = 0, x = [0.936, 0.2] }]
[reference]
weights = [0.0, 1.0]
[design]
beta = 0.2
beta_relaxed = 0.2
hidden_layers = [8]
"""


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    folder = tmp_path_factory.mktemp("closed_loop")
    shutil.copy(ROOT / "problems" / "cstr.py", folder / "cstr.py")
    (folder / "short.toml").write_text(SCENARIO)
    return load_scenario(folder / "short.toml")


@pytest.fixture(scope="module")
def model(scenario):
    return scenario.model


def _pair(model, degree):
    line = state_line(model, 0, 1.0, 5)
    settings = CommonMetricSettings(x_count=5, extra_states=line, degree=degree,
                                    tol=1e-3 if degree == 0 else 1e-2)
    result = common_metric(model, settings, check=False)
    assert result.feasible and result.beta > 0.15
    return result


@pytest.fixture(scope="module")
def constant_pair(model):
    return _pair(model, 0)


@pytest.fixture(scope="module")
def affine_pair(model):
    return _pair(model, 1)


@pytest.fixture(scope="module")
def controller(model, constant_pair):
    return GeodesicController(model, constant_pair.casadi_function())


@pytest.fixture(scope="module")
def true_equilibrium(model):
    ref = ReferenceGenerator(model, weights=[0.0, 1.0]).solve(SETPOINT, TRUE_DA)
    assert ref.success
    return ref.x_ref


def known_parameter(scenario, steps=40, x0=(0.6, 0.01)):
    return replace(scenario, initial_estimate=TRUE_DA.copy(), estimator_start=None, steps=steps,
                   x0=np.array(x0, dtype=float))


def assert_certified_decrease(result, beta, at_least=20):
    """``d_{k+1} ≤ sqrt(1 − β) d_k`` after every step whose input was not saturated."""
    d = result.distance
    steps = [k for k in range(d.size - 1) if not result.saturated[k] and d[k] > 1e-10]
    assert len(steps) >= at_least
    for k in steps:
        assert d[k + 1] <= np.sqrt(1.0 - beta) * d[k] + 1e-9, (k, d[k + 1] / d[k])


@pytest.mark.parametrize("x0", [(0.6, 0.01), (0.15, 0.9), (1.05, -0.05)])
def test_known_parameter_converges_at_the_certified_rate(scenario, controller, constant_pair,
                                                         true_equilibrium, x0):
    s = known_parameter(scenario, x0=x0)
    result = simulate_scenario(s, controller)
    assert not result.estimator_on
    np.testing.assert_array_equal(result.estimate, np.tile(TRUE_DA, (s.steps, 1)))
    np.testing.assert_allclose(result.x_ref, np.tile(true_equilibrium, (s.steps, 1)),
                               rtol=0, atol=1e-10)
    assert result.faults == {"geodesic_fallback": 0, "estimator_failed": 0,
                             "reference_failed": 0, "measurement_invalid": 0, "saturated": 0,
                             "outside_box": 0}
    assert_certified_decrease(result, constant_pair.beta)
    # the constant metric bounds the Euclidean error by d / sqrt(λ_min(M))
    bound = result.distance[-1] / np.sqrt(np.linalg.eigvalsh(constant_pair.M)[0])
    error = np.linalg.norm(result.x[-1] - true_equilibrium)
    assert error <= bound * (1 + 1e-6) and error < 1e-3
    np.testing.assert_array_equal(result.y, result.x)  # no noise


def test_curved_geodesic_converges_at_the_certified_rate(scenario, model, affine_pair,
                                                         true_equilibrium):
    ctrl = GeodesicController(model, affine_pair.casadi_function())
    result = simulate_scenario(known_parameter(scenario), ctrl)
    assert result.faults["geodesic_fallback"] == 0
    assert_certified_decrease(result, affine_pair.beta)
    assert np.linalg.norm(result.x[-1] - true_equilibrium) < 1e-3


def test_estimator_removes_the_offset(scenario, controller, true_equilibrium):
    result = simulate_scenario(scenario, controller)
    assert result.estimator_on and result.faults["estimator_failed"] == 0
    # the estimate is held until the estimator starts at step 2
    np.testing.assert_array_equal(result.estimate[:2], np.tile(scenario.initial_estimate, (2, 1)))
    np.testing.assert_allclose(result.estimate[-1], TRUE_DA, rtol=1e-3)
    assert np.linalg.norm(result.x[-1] - true_equilibrium) < 1e-4
    np.testing.assert_allclose(result.x_ref[-1], true_equilibrium, atol=1e-6)


@pytest.mark.parametrize("estimate", [(3.0, 3.0), (1.2, 3.3)])
def test_wrong_estimate_offset_and_its_removal(scenario, controller, true_equilibrium, estimate):
    s = replace(scenario, initial_estimate=np.array(estimate))
    held = simulate_scenario(s, controller, estimator_on=False)
    assert not held.estimator_on
    np.testing.assert_array_equal(held.estimate[-1], estimate)
    assert np.linalg.norm(held.x[-1] - true_equilibrium) > 1e-3  # the biased equilibrium
    adaptive = simulate_scenario(s, controller)
    np.testing.assert_allclose(adaptive.estimate[-1], TRUE_DA, rtol=1e-3)
    assert np.linalg.norm(adaptive.x[-1] - true_equilibrium) < 1e-4


def test_failing_estimator_is_counted_and_the_loop_continues(scenario, controller):
    s = replace(scenario, steps=20)
    result = simulate_scenario(s, controller, mhe_settings=MheSettings(max_iter=0))
    assert result.fault_steps()["estimator_failed"] == list(range(2, 20))
    assert result.faults["estimator_failed"] == 18
    np.testing.assert_array_equal(result.estimate, np.tile(s.initial_estimate, (20, 1)))
    assert result.x.shape == (21, 2) and np.all(np.isfinite(result.x))
    # the loop still settles, at the equilibrium of the wrong estimate
    assert np.linalg.norm(result.x[-1] - result.x_ref[-1]) < 0.05


def test_failing_geodesic_falls_back_and_the_loop_converges(scenario, model, affine_pair,
                                                            true_equilibrium):
    ctrl = GeodesicController(model, affine_pair.casadi_function(), GeodesicSettings(max_iter=0))
    s = known_parameter(scenario)
    result = simulate_scenario(s, ctrl)
    assert result.faults["geodesic_fallback"] == s.steps
    assert result.fault_steps()["geodesic_fallback"] == list(range(s.steps))
    assert np.linalg.norm(result.x[-1] - true_equilibrium) < 1e-3
    assert np.all(np.diff(result.distance) < 0)


class FailingAfter:
    """A reference generator whose solves fail from step ``k`` on."""

    def __init__(self, generator, k):
        self.generator, self.k, self.calls = generator, k, 0

    def reset(self):
        self.calls = 0
        self.generator.reset()

    def solve(self, x_sp, estimate):
        self.calls += 1
        if self.calls > self.k:
            return ReferenceResult(np.full(2, np.nan), np.full(1, np.nan), False, np.inf,
                                   "forced failure")
        return self.generator.solve(x_sp, estimate)


def test_failing_reference_keeps_the_last_feasible_one(scenario, model, controller):
    s = replace(scenario, steps=30)
    reference = FailingAfter(ReferenceGenerator(model, weights=[0.0, 1.0]), 5)
    result = simulate_scenario(s, controller, reference=reference)
    assert result.fault_steps()["reference_failed"] == list(range(5, 30))
    np.testing.assert_array_equal(result.x_ref[5:], np.tile(result.x_ref[4], (25, 1)))
    np.testing.assert_array_equal(result.u_ref[5:], np.tile(result.u_ref[4], (25, 1)))
    assert np.all(np.isfinite(result.x)) and np.all(np.isfinite(result.u))


def test_poisoned_measurement_is_counted_and_the_loop_continues(scenario, controller,
                                                                true_equilibrium):
    s = replace(scenario, steps=60)
    poisoned = {10, 11, 30}

    def sensor(k, y):
        if k in poisoned:
            y[0] = np.nan
        return y

    result = simulate_scenario(s, controller, measurement=sensor)
    assert result.fault_steps()["measurement_invalid"] == sorted(poisoned)
    assert result.faults["estimator_failed"] == 0  # windows holding the bad sample skip it
    np.testing.assert_array_equal(result.u[10], result.u[9])  # input held
    assert np.all(np.isfinite(result.x)) and np.all(np.isfinite(result.u))
    np.testing.assert_allclose(result.estimate[-1], TRUE_DA, rtol=1e-3)
    assert np.linalg.norm(result.x[-1] - true_equilibrium) < 1e-4


def test_no_reference_is_logged_before_the_first_valid_measurement(scenario, controller):
    """Found by a review: a bad first sample logged x_ref = 0, outside the state box."""
    def sensor(k, y):
        if k == 0:
            y[:] = np.inf
        return y

    result = simulate_scenario(replace(scenario, steps=5), controller, measurement=sensor)
    assert np.all(np.isnan(result.x_ref[0])) and np.all(np.isnan(result.u_ref[0]))
    assert np.all(np.isfinite(result.x_ref[1:])) and np.all(np.isfinite(result.u[1:]))


def test_wrong_estimate_stays_within_the_lemma1_bound(scenario, controller, constant_pair):
    from ccm_casadi.report import lemma1_bound
    s = replace(scenario, estimator_start=None, initial_estimate=np.array([3.0, 3.0]))
    result = simulate_scenario(s, controller)
    # the constant pair contracts the plant at every r of the box at its β
    bound = lemma1_bound(s, result, constant_pair.metric_batch(), constant_pair.beta)
    assert np.all(np.isfinite(bound))
    assert np.all(result.distance <= bound * (1 + 1e-9) + 1e-12)
    # the offset is real, so the bound is not trivially met by a vanishing distance
    assert result.distance[-1] > 1e-3


@pytest.mark.parametrize("name, value", [
    ("x0", [0.6]), ("x0", [np.nan, 0.01]), ("true_parameter", [1.25]),
    ("true_parameter", [np.nan, 1.0]), ("steps", 2.5), ("steps", "3"), ("steps", 0),
    ("estimator_start", -1), ("estimator_start", np.nan), ("initial_estimate", [1.0, 2.0, 3.0]),
    ("noise_std", [-0.1, 0.0])])
def test_a_wrong_argument_is_named_not_broadcast(scenario, controller, name, value):
    """Found by a review: x0 = [0.6] was broadcast to both states, a one-entry parameter and
    steps = 2.5 or "3" were accepted, and NaN inputs ran the whole loop on NaN."""
    s = scenario
    args = dict(x0=s.x0, true_parameter=s.true_parameter, steps=5, estimator_start=None)
    args[name] = value
    with pytest.raises(ConfigError, match=name):
        simulate(s.model, controller, None, ReferenceGenerator(s.model, weights=[0.0, 1.0]),
                 args.pop("x0"), s.setpoints, args.pop("true_parameter"), args.pop("steps"),
                 **args)


def test_a_held_estimate_that_is_not_finite_is_not_a_success(model):
    held = HeldEstimate(model).step(None, None, [np.nan, 1.0])
    assert not held.success and held.status == "non-finite estimate"
    assert HeldEstimate(model).step(None, None, [1.25, 1.375]).success
