"""Every part of the package on two plants it was not written for (issue 12, item 3).

- ``problems/chemostat.py``: 2 states, 1 input, a state-dependent input matrix
  ``g(x) = dt (−X, S_in − S)``;
- ``problems/fermenter.py``: 3 states, 2 inputs, ``g(x)`` state-dependent too.

Each plant gets a tiny training (two small layers, two rounds, a coarse grid);
the other parts run on that pair: the grid certificate, the verifier, the
reference generator, the geodesic controller, the moving-horizon estimator, the
closed loop, the common-metric SDP and the C export.
"""

import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ccm_casadi.certificate import casadi_metric_batch, certify
from ccm_casadi.closed_loop import simulate_scenario
from ccm_casadi.codegen import (
    RETURN_CODES,
    CController,
    ExportSettings,
    build_shared_library,
    export_controller,
)
from ccm_casadi.common_metric import CommonMetricSettings, common_metric
from ccm_casadi.errors import ModelError
from ccm_casadi.geodesic import GeodesicController, GeodesicSettings
from ccm_casadi.mhe import MheSettings, MovingHorizonEstimator
from ccm_casadi.model import load_model
from ccm_casadi.network import MetricNetwork
from ccm_casadi.reference import ReferenceGenerator
from ccm_casadi.scenario import load_scenario
from ccm_casadi.training import TrainingSettings, train
from ccm_casadi.verify import box_bounds, centre_rates, rate_problem, verify

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = ROOT / "problems"
CC = shutil.which("cc")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler `cc` on PATH")

# name -> (tiny training settings, hidden layers)
TINY = {
    "chemostat": (TrainingSettings(beta=0.03, beta_relaxed=None, x_count=4, u_count=2,
                                   r_count=2, rounds=2, max_iter=40, check_points=500,
                                   add_per_round=100, seed=1), (6, 6)),
    "fermenter": (TrainingSettings(beta=0.04, beta_relaxed=None, x_count=3, u_count=2,
                                   r_count=2, rounds=2, max_iter=40, check_points=500,
                                   add_per_round=100, seed=1), (6, 6)),
}
PLANTS = sorted(TINY)


@pytest.fixture(scope="module", params=PLANTS)
def plant(request):
    """The plant, its scenario and a tinily trained pair (trained once per plant)."""
    name = request.param
    model = load_model(PROBLEMS / f"{name}.py")
    scenario = load_scenario(PROBLEMS / f"{name}.toml")
    settings, hidden = TINY[name]
    network = MetricNetwork.for_model(model, hidden_layers=hidden)
    result = train(model, network, settings)
    metric = network.casadi_function(result.weights)
    return {"name": name, "model": model, "scenario": scenario, "network": network,
            "result": result, "metric": metric, "beta": settings.beta}


def _random_points(model, count, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(*model.state_box.T, (count, model.n))
    U = rng.uniform(*model.input_box.T, (count, model.m))
    R = rng.uniform(*model.parameter_box.T, (count, model.l))
    return X, U, R


def _equilibrium(scenario, r=None):
    r = scenario.true_parameter if r is None else r
    generator = ReferenceGenerator(scenario.model, weights=scenario.reference_weights)
    ref = generator.solve(scenario.setpoints[0].x, r)
    assert ref.success, ref
    return ref.x_ref, ref.u_ref


# ----------------------------------------------------------------- the models
@pytest.mark.parametrize("name", PLANTS)
def test_model_jacobians_match_finite_differences(name):
    model = load_model(PROBLEMS / f"{name}.py")
    X, U, R = _random_points(model, 20)
    model.check_finite(X, U, R, where="random points")
    h = 1e-6
    for x, u, r in zip(X, U, R, strict=True):
        _, A, B = (np.array(v) for v in model.linearisation(x, u, r))
        def step(x_, u_, r=r):
            return np.array(model.step(x_, u_, r)).ravel()
        A_fd = np.column_stack([(step(x + h * e, u) - step(x - h * e, u)) / (2 * h)
                                for e in np.eye(model.n)])
        B_fd = np.column_stack([(step(x, u + h * e) - step(x, u - h * e)) / (2 * h)
                                for e in np.eye(model.m)])
        np.testing.assert_allclose(A, A_fd, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(B, B_fd, rtol=1e-6, atol=1e-8)
    # the input matrix depends on the state: B differs between two states
    _, _, B0 = model.linearisation(X[0], U[0], R[0])
    _, _, B1 = model.linearisation(X[1], U[0], R[0])
    assert np.abs(np.array(B0) - np.array(B1)).max() > 1e-3
    assert (model.n, model.m) == {"chemostat": (2, 1), "fermenter": (3, 2)}[name]


def test_model_refuses_a_point_where_the_kinetics_divide_by_zero():
    model = load_model(PROBLEMS / "chemostat.py")
    bad = np.array([[1.0, -0.5]])  # S = −K_s: the Monod term divides by zero
    with pytest.raises(ModelError, match="not finite"):
        model.check_finite(bad, [[0.2]], [[0.5, 0.5]], where="a bad grid")


@pytest.mark.parametrize("name", PLANTS)
def test_scenario_setpoints_have_interior_equilibria(name):
    scenario = load_scenario(PROBLEMS / f"{name}.toml")
    model = scenario.model
    generator = ReferenceGenerator(model, weights=scenario.reference_weights)
    for sp in scenario.setpoints:
        for r in (scenario.true_parameter, scenario.initial_estimate):
            ref = generator.solve(sp.x, r)
            assert ref.success
            x_next = np.array(model.step(ref.x_ref, ref.u_ref, r)).ravel()
            np.testing.assert_allclose(x_next, ref.x_ref, atol=1e-7)
            assert np.all(ref.x_ref > model.state_box[:, 0])
            assert np.all(ref.x_ref < model.state_box[:, 1])
            held = scenario.reference_weights > 0
            if r is scenario.true_parameter:
                np.testing.assert_allclose(ref.x_ref[held], np.asarray(sp.x)[held], atol=1e-6)
    assert np.all(scenario.model.parameter_box[:, 0] <= scenario.true_parameter)
    assert np.all(scenario.true_parameter <= scenario.model.parameter_box[:, 1])


# ------------------------------------------------------ training and certificates
def test_tiny_training_and_grid_certificate(plant):
    model, result = plant["model"], plant["result"]
    assert np.all(np.isfinite(result.weights))
    assert 1 <= len(result.rounds) <= 2
    cert = certify(casadi_metric_batch(plant["metric"]), model, plant["beta"],
                   x_count=5 if model.n == 2 else 3, u_count=2, r_count=2)
    assert cert.points > 0 and np.isfinite(cert.worst_rate)
    # two rounds on a coarse grid: most held-out points already hold the rate
    assert cert.fraction >= 0.8, (cert.fraction, cert.worst_rate)
    M, K = plant["metric"](model.state_box.mean(axis=1), model.parameter_box.mean(axis=1))
    assert np.array(K).shape == (model.m, model.n)
    assert np.linalg.eigvalsh(np.array(M))[0] >= plant["network"].m_floor - 1e-12


@pytest.mark.parametrize("robust", [False, True])
def test_verified_bound_never_exceeds_sampled_rates(plant, robust):
    model = plant["model"]
    problem = rate_problem(model, plant["metric"], robust=robust, network=plant["network"],
                           weights=plant["result"].weights)
    rng = np.random.default_rng(7)
    D = problem.domain_box
    Z = rng.uniform(D[:, 0], D[:, 1], (2000, D.shape[0]))
    rates = centre_rates(problem, Z)
    sampled = rates[np.isfinite(rates)]
    assert sampled.size > 100
    # a small budget over the whole domain: sound, though here not yet finite
    res = verify(problem, max_boxes=600, initial_split=1, batch=64, chunk=64)
    assert res.verified_beta <= sampled.min() + 1e-12
    assert res.verified_beta <= res.falsified_worst + 1e-12
    # small boxes around sampled points are bounded, below every rate sampled inside
    width = 0.005 * (D[:, 1] - D[:, 0])
    centres = Z[np.isfinite(rates)][:40]
    lo = np.clip(centres - width, D[:, 0], D[:, 1])
    hi = np.clip(centres + width, D[:, 0], D[:, 1])
    lower = box_bounds(problem, lo, hi)["lower"]
    assert np.mean(np.isfinite(lower)) >= 0.5, lower
    for a, b, bound in zip(lo, hi, lower, strict=True):
        inside = centre_rates(problem, rng.uniform(a, b, (50, D.shape[0])))
        inside = inside[np.isfinite(inside)]
        if inside.size:
            assert bound <= inside.min() + 1e-12


# ------------------------------------------------------------- online parts
def test_reference_geodesic_and_control_law(plant):
    scenario, model = plant["scenario"], plant["model"]
    x_ref, u_ref = _equilibrium(scenario)
    controller = GeodesicController(model, plant["metric"], GeodesicSettings())
    at_ref = controller.control(x_ref, x_ref, u_ref, scenario.true_parameter)
    np.testing.assert_allclose(at_ref.u, u_ref, atol=1e-12)
    assert at_ref.distance == pytest.approx(0.0, abs=1e-12)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = rng.uniform(*model.state_box.T)
        res = controller.control(x, x_ref, u_ref, scenario.initial_estimate)
        assert res.success and not res.fallback, res.status
        assert res.u.shape == (model.m,) and res.distance > 0
        assert np.all(res.u >= model.input_box[:, 0] - 1e-12)
        assert np.all(res.u <= model.input_box[:, 1] + 1e-12)
        # a straight line is a curve: the geodesic's energy is no larger
        M, _ = plant["metric"]((x + x_ref) / 2, scenario.initial_estimate)
        assert res.energy <= 1.5 * float((x - x_ref) @ np.array(M) @ (x - x_ref)) + 1e-9


def test_moving_horizon_estimator_recovers_the_parameter(plant):
    scenario, model = plant["scenario"], plant["model"]
    x_ref, u_ref = _equilibrium(scenario)
    rng = np.random.default_rng(5)
    steps = 12
    x = np.zeros((steps + 1, model.n))
    x[0] = scenario.x0
    u = np.clip(u_ref + 0.05 * rng.standard_normal((steps, model.m)), *model.input_box.T)
    for k in range(steps):
        x[k + 1] = np.array(model.step(x[k], u[k], scenario.true_parameter)).ravel()
    mhe = MovingHorizonEstimator(model, 10, MheSettings(prior_weight=1e-6))
    res = mhe.update(x, u, scenario.initial_estimate)
    assert res.success, res.message
    np.testing.assert_allclose(res.estimate, scenario.true_parameter, rtol=1e-3)


def test_closed_loop_runs_with_the_estimator(plant):
    scenario = replace(plant["scenario"], steps=15, setpoints=plant["scenario"].setpoints[:1])
    controller = GeodesicController(scenario.model, plant["metric"])
    result = simulate_scenario(scenario, controller)
    assert result.estimator_on
    assert result.x.shape == (16, scenario.model.n) and result.u.shape == (15, scenario.model.m)
    assert np.all(np.isfinite(result.x)) and np.all(np.isfinite(result.distance))
    assert result.faults["estimator_failed"] == 0 and result.faults["reference_failed"] == 0
    assert result.faults["geodesic_fallback"] == 0
    # the estimate moves from the initial guess towards the true parameter
    start = np.abs(scenario.initial_estimate - scenario.true_parameter)
    end = np.abs(result.estimate[-1] - scenario.true_parameter)
    assert np.all(end < 0.5 * start), (result.estimate[-1], scenario.true_parameter)


# ------------------------------------------------------------- common metric
def test_common_metric_sdp():
    chemostat = load_model(PROBLEMS / "chemostat.py")
    fermenter = load_model(PROBLEMS / "fermenter.py")
    # a constant metric cannot contract the chemostat on its whole box: the
    # direction of g(x) turns too much; W(x) affine in x can
    constant = common_metric(chemostat, CommonMetricSettings(x_count=4, tol=2e-2), check=False)
    assert not constant.feasible
    # A depends on 1/Y and μ_max/Y: the parameter box is gridded, and the message says why
    assert not chemostat.affine_in_parameter()
    assert constant.message.startswith("A, B not affine in r: LMIs on a grid"), constant.message
    affine = common_metric(chemostat, CommonMetricSettings(x_count=4, degree=1, tol=2e-2,
                                                           r_mode="grid", r_count=2),
                           check=False)
    assert affine.feasible and affine.beta > 0.01
    three = common_metric(fermenter, CommonMetricSettings(x_count=3, tol=2e-2, r_mode="grid",
                                                          r_count=2), check=False)
    assert three.feasible and three.beta > 0.005
    M = np.array(three.M)
    assert M.shape == (3, 3) and np.linalg.eigvalsh(M)[0] > 0
    assert np.array(three.K).shape == (2, 3)


# ------------------------------------------------------------------ C export
@needs_cc
def test_c_export_compiles_and_agrees_with_python(plant, tmp_path):
    model, metric = plant["model"], plant["metric"]
    exported = export_controller(model, metric, ExportSettings(), tmp_path)
    lib = build_shared_library(exported, cflags=("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror",
                                                 "-pedantic"))
    c = CController(lib, model, n_interior=model.n * (GeodesicSettings().degree - 1))
    python = GeodesicController(model, metric, GeodesicSettings())
    rng = np.random.default_rng(11)
    x_ref, u_ref = _equilibrium(plant["scenario"])
    for _ in range(20):
        x = rng.uniform(*model.state_box.T)
        r_hat = rng.uniform(*model.parameter_box.T)
        py = python.control(x, x_ref, u_ref, r_hat)
        res = c.control(x, x_ref, u_ref, r_hat)
        assert res.code == RETURN_CODES["CCM_OK"]
        assert res.u.shape == (model.m,)
        np.testing.assert_allclose(res.u, py.u, rtol=0, atol=1e-7)
