"""The parts-based closed loop (closed_loop.simulate) and the fast online solvers.

On the paper example (the committed pair): ``simulate`` with the parts gives
the trajectory of ``simulate_scenario``; the Newton solvers (compiled C
geodesic kernel, projected Newton MHE, KKT Newton reference) give IPOPT's
answers to tolerance; the parts satisfy the protocols.
"""

import shutil
from dataclasses import replace
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from ccm_casadi.closed_loop import estimator_settings, simulate, simulate_scenario, step_timings
from ccm_casadi.errors import ConfigError
from ccm_casadi.geodesic import GeodesicController, GeodesicSettings
from ccm_casadi.mhe import HeldEstimate, MovingHorizonEstimator
from ccm_casadi.protocols import Controller, Estimator, Reference, StepResult
from ccm_casadi.reference import ReferenceGenerator, ReferenceSettings
from ccm_casadi.scenario import load_scenario
from ccm_casadi.solvers import SolverStats

ROOT = Path(__file__).resolve().parents[1]
needs_cc = pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler `cc` on PATH")
FIELDS = ("x", "y", "x_ref", "u_ref", "u", "estimate", "distance")


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(ROOT / "problems" / "paper_example.toml")


@pytest.fixture(scope="module")
def metric():
    return ca.Function.load(str(ROOT / "reports" / "paper_example" / "metric.casadi"))


@pytest.fixture(scope="module")
def ipopt_loop(scenario, metric):
    return simulate_scenario(scenario, GeodesicController(scenario.model, metric))


def _parts(scenario, metric, solver="ipopt"):
    model = scenario.model
    return (GeodesicController(model, metric, GeodesicSettings(solver=solver)),
            MovingHorizonEstimator(model, scenario.horizon,
                                   replace(estimator_settings(scenario), solver=solver)),
            ReferenceGenerator(model, scenario.reference_weights,
                               ReferenceSettings(solver=solver)))


def _run(scenario, parts, **kw):
    s = scenario
    args = dict(x0=s.x0, setpoints=s.setpoints, true_parameter=s.true_parameter, steps=s.steps,
                initial_estimate=s.initial_estimate, estimator_start=s.estimator_start)
    args.update(kw)
    return simulate(s.model, *parts, **args)


def test_simulate_from_parts_equals_simulate_scenario(scenario, metric, ipopt_loop):
    result = _run(scenario, _parts(scenario, metric))
    for name in FIELDS:
        np.testing.assert_allclose(getattr(result, name), getattr(ipopt_loop, name),
                                   rtol=0, atol=1e-12, err_msg=name)
    assert result.faults == ipopt_loop.faults and result.estimator_on
    # the run means something: the estimate and the state converge
    assert np.abs(result.estimate[-1] - scenario.true_parameter).max() < 1e-6
    assert np.abs(result.x[-1] - result.x_ref[-1]).max() < 1e-3


def test_held_estimate_is_the_estimator_off_run(scenario, metric):
    off = simulate_scenario(scenario, GeodesicController(scenario.model, metric),
                            estimator_on=False)
    parts = list(_parts(scenario, metric))
    parts[1] = HeldEstimate(scenario.model)
    held = _run(scenario, parts)
    for name in FIELDS:
        np.testing.assert_allclose(getattr(held, name), getattr(off, name), rtol=0, atol=1e-12)
    assert not held.estimator_on and not off.estimator_on
    assert np.all(held.estimate == scenario.initial_estimate)


def test_setpoint_forms_and_defaults(scenario, metric):
    parts = _parts(scenario, metric)
    s = scenario
    pairs = _run(s, parts, setpoints=[(sp.step, sp.x) for sp in s.setpoints], steps=12)
    dicts = _run(s, parts, setpoints=[{"step": sp.step, "x": sp.x} for sp in s.setpoints],
                 steps=12)
    np.testing.assert_array_equal(pairs.x, dicts.x)
    constant = simulate(s.model, *parts, s.x0, s.setpoints[0].x, s.true_parameter, 5,
                        estimator_start=None)  # default estimate: the box centre
    np.testing.assert_array_equal(constant.estimate, np.tile(s.model.parameter_box.mean(1),
                                                             (5, 1)))
    with pytest.raises(ValueError, match="step 0"):
        simulate(s.model, *parts, s.x0, [(3, s.setpoints[0].x)], s.true_parameter, 5)


def test_parts_satisfy_the_protocols(scenario, metric):
    controller, estimator, reference = _parts(scenario, metric)
    assert isinstance(controller, Controller)
    assert isinstance(estimator, Estimator) and isinstance(HeldEstimate(), Estimator)
    assert isinstance(reference, Reference)
    results = [controller.step([0.9, 0.25], [0.936, 0.2], [0.5], [1.3, 1.4]),
               estimator.step(np.tile([0.9, 0.2], (3, 1)), np.full((2, 1), 0.5), [1.3, 1.4]),
               reference.step([0.936, 0.2], [1.3, 1.4]), HeldEstimate().step([], [], [1.0])]
    for res in results:
        assert isinstance(res, StepResult) and res.success
        assert isinstance(res.stats, SolverStats) and isinstance(res.status, str)
        assert res.seconds >= 0
    assert results[2].message == results[2].status  # the pre-protocol name still works


def test_step_timings(ipopt_loop):
    t = step_timings(ipopt_loop)
    assert set(t) == {"mhe", "reference", "geodesic", "control_step"}
    assert t["control_step"]["steps"] == ipopt_loop.u.shape[0]
    assert t["mhe"]["steps"] == ipopt_loop.u.shape[0] - 2  # from estimator_start = 2
    assert t["control_step"]["median"] >= t["geodesic"]["median"] > 0


def test_newton_estimator_and_reference_match_ipopt(scenario, metric, ipopt_loop):
    controller, estimator, reference = _parts(scenario, metric, "newton")
    controller = GeodesicController(scenario.model, metric)  # the IPOPT geodesic
    counts = {"estimator": [], "reference": []}

    class Count:
        def __init__(self, inner, name):
            self.inner, self.name = inner, name

        def reset(self):
            self.inner.reset()

        def step(self, *args):
            res = self.inner.step(*args)
            counts[self.name].append(res.stats.solver)
            return res

    fast = _run(scenario, (controller, Count(estimator, "estimator"),
                           Count(reference, "reference")))
    for name in FIELDS:
        np.testing.assert_allclose(getattr(fast, name), getattr(ipopt_loop, name), rtol=0,
                                   atol=1e-8, err_msg=name)
    # Newton did the work (IPOPT only for the reference's first, cold, call)
    assert counts["estimator"].count("newton") == len(counts["estimator"])
    assert counts["reference"][0] == "ipopt"
    assert counts["reference"][1:].count("newton") == len(counts["reference"]) - 1


def test_newton_falls_back_to_ipopt(scenario):
    model = scenario.model
    gen = ReferenceGenerator(model, [1.0, 1.0], ReferenceSettings(solver="newton"))
    first = gen.step([0.9, 1.5], scenario.true_parameter)  # x2 at its upper bound
    again = gen.step([0.9, 1.5], scenario.true_parameter)
    assert first.success and again.success
    assert again.stats.solver == "ipopt" and "bound" in again.status
    np.testing.assert_allclose(again.x_ref, first.x_ref, atol=1e-9)
    est = MovingHorizonEstimator(model, 5, replace(estimator_settings(scenario), solver="newton",
                                                   newton_max_iter=1))
    X = np.array([[0.6, 0.01], [0.62, 0.05], [0.65, 0.09], [0.67, 0.12]])
    res = est.step(X, np.full((3, 1), 0.4), scenario.initial_estimate)
    assert res.stats.solver == "ipopt" and res.status.startswith("newton:")


@needs_cc
def test_compiled_geodesic_matches_ipopt(scenario, metric, ipopt_loop):
    fast_parts = _parts(scenario, metric, "newton")
    fast = _run(scenario, fast_parts)
    for name in FIELDS:
        np.testing.assert_allclose(getattr(fast, name), getattr(ipopt_loop, name), rtol=0,
                                   atol=1e-8, err_msg=name)
    assert fast.faults == ipopt_loop.faults
    ctrl = fast_parts[0]
    res = ctrl.step([0.9, 0.25], [0.936, 0.2], [0.5], [1.3, 1.4])
    ref = GeodesicController(scenario.model, metric).step([0.9, 0.25], [0.936, 0.2], [0.5],
                                                          [1.3, 1.4])
    assert res.stats.solver == "newton" and res.success and not res.fallback
    np.testing.assert_allclose(res.u, ref.u, atol=1e-9)
    np.testing.assert_allclose(res.interior, ref.interior, atol=1e-7)
    np.testing.assert_allclose(res.coefficients, ref.coefficients, atol=1e-7)
    assert abs(res.energy - ref.energy) < 1e-12


@pytest.mark.parametrize("cls, kwargs, name", [
    (GeodesicSettings, {"degree": 1}, "degree"), (GeodesicSettings, {"nodes": 2}, "nodes"),
    (GeodesicSettings, {"tol": -1.0}, "tol"), (GeodesicSettings, {"max_iter": 1.5}, "max_iter"),
    (GeodesicSettings, {"quadrature": "simpson"}, "quadrature"),
    (GeodesicSettings, {"solver": "sqp"}, "solver"),
    (GeodesicSettings, {"warm_start": "no"}, "warm_start"),
    (ReferenceSettings, {"residual_tolerance": 0.0}, "residual_tolerance"),
    (ReferenceSettings, {"newton_steps": -1}, "newton_steps"),
    (ReferenceSettings, {"max_iter": True}, "max_iter"),
    (ReferenceSettings, {"bound_margin": np.inf}, "bound_margin"),
    (ReferenceSettings, {"solver": "qrqp"}, "solver"),
    (ReferenceSettings, {"ipopt_options": []}, "ipopt_options"),
])
def test_bad_settings_raise_config_error(cls, kwargs, name):
    with pytest.raises(ConfigError, match=name):
        cls(**kwargs)
