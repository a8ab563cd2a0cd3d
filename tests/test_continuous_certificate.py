"""The continuous certificate: verified ≤ falsified, robust shortcut, settings, counterexamples.

Also the verifier's training points (:class:`VerifierCounterexamples`).
"""

import casadi as ca
import numpy as np
import pytest

from ccm_casadi.continuous_certificate import (
    VerificationSettings,
    VerifierCounterexamples,
    certify_continuous,
)
from ccm_casadi.errors import ConfigError
from ccm_casadi.falsify import FalsifierCounterexamples
from ccm_casadi.model import Model, load_model
from ccm_casadi.network import MetricNetwork
from ccm_casadi.training import TrainingSettings
from ccm_casadi.verify import centre_rates, rate_problem


def _face():
    def dynamics(x, r):
        return x + 0 * r, ca.DM([[1.0]])
    model = Model(dynamics=dynamics, state_box=[[0, 1]], input_box=[[-1, 1]],
                  parameter_box=[[0, 1]], dt=1.0, name="face")
    x, r = ca.SX.sym("x", 1), ca.SX.sym("r", 1)
    return model, x, r


def test_face_problem_verified_below_falsified_and_robust_equals_nominal():
    model, x, r = _face()
    metric = ca.Function("metric", [x, r], [1 + x, ca.DM([[-0.5]])], ["x", "r"], ["M", "K"])
    out = certify_continuous(model, metric, settings=VerificationSettings(
        tol=1e-3, max_boxes=30_000, robust_max_boxes=30_000, falsifier_starts=6))
    assert out["verified_beta"] <= out["falsified_worst"] <= 0.5 + 1e-9
    assert out["falsified_worst"] == pytest.approx(0.5, abs=1e-6)
    assert out["verified_beta"] >= 0.5 - 2e-3
    assert out["consistent"]
    assert out["robust"].get("equal_to_nominal") is True      # M, K do not depend on r̂
    assert out["verified_beta_relaxed"] == out["verified_beta"]


def test_parameter_dependent_metric_gets_its_own_robust_search():
    model, x, r = _face()
    metric = ca.Function("metric", [x, r], [1 + x + r, ca.DM([[-0.5]])], ["x", "r"],
                         ["M", "K"])
    out = certify_continuous(model, metric, settings=VerificationSettings(
        tol=2e-3, max_boxes=20_000, robust_max_boxes=20_000, falsifier_starts=6))
    assert "equal_to_nominal" not in out["robust"]
    assert out["verified_beta_relaxed"] <= out["falsified_worst_relaxed"]
    # with r̂ free the ratio (1 + x+ + r̂)/(1 + x + r̂) is worst at r̂ = 0: the nominal case is
    # at most as bad as the robust one
    assert out["falsified_worst_relaxed"] <= out["falsified_worst"] + 1e-9


@pytest.mark.parametrize("bad", [dict(tol=0.0), dict(max_boxes=0), dict(chunk=-1),
                                 dict(falsifier_starts=-2), dict(tol=float("nan"))])
def test_settings_refuse_bad_values(bad):
    with pytest.raises(ConfigError):
        VerificationSettings(**bad)


def test_counterexamples_are_domain_points_below_the_design_rate():
    model = load_model("problems/cstr.py")
    net = MetricNetwork.for_model(model, hidden_layers=(5,))
    w = net.initial_weights(0)
    source = FalsifierCounterexamples(model, net, beta=0.26, beta_relaxed=0.21, starts=6)
    rows = source(w, 1)
    n, m, l = model.n, model.m, model.l
    assert rows.shape[1] == n + m + 2 * l and rows.shape[0] > 0
    X, U, R = rows[:, :n], rows[:, n:n + m], rows[:, n + m:n + m + l]
    xn = np.array(model.step.map(rows.shape[0])(X.T, U.T, R.T)).T
    box = model.state_box
    assert np.all((xn >= box[:, 0]) & (xn <= box[:, 1]))
    assert source.log[0]["nominal"]["worst"] < 0.26
    again = source(w, 2)        # the previous minima are searched again: never lost
    assert source.log[1]["nominal"]["worst"] <= source.log[0]["nominal"]["worst"] + 1e-9
    assert again.shape[0] >= 1


def test_verifier_points_where_the_design_rate_is_not_proved():
    model = load_model("problems/cstr.py")
    net = MetricNetwork.for_model(model, hidden_layers=(5,))
    w = net.initial_weights(0)
    n, m, l = model.n, model.m, model.l
    source = VerifierCounterexamples(model, net, 0.26, max_boxes=2_000, margin=0.005, points=16)
    rows = source(w, 3)
    assert rows.shape[1] == n + m + 2 * l + 1 and 1 <= rows.shape[0] <= 17
    X, U, R = rows[:, :n], rows[:, n:n + m], rows[:, n + m:n + m + l]
    assert np.array_equal(rows[:, n + m + l:n + m + 2 * l], R)          # nominal: r̂ = r
    xn = np.array(model.step.map(rows.shape[0])(X.T, U.T, R.T)).T
    box = model.state_box
    assert np.all((xn >= box[:, 0]) & (xn <= box[:, 1]))                # domain points
    assert np.all(rows[:, -1] >= 0.26 + 0.005)
    here = centre_rates(rate_problem(model, net.casadi_function(w), network=net, weights=w),
                        rows[:, :n + m + l])
    step = rows[:, -1] - here                  # each point asks more than the pair gives
    assert np.all((step >= 0.005 - 1e-12) & (step <= 0.02 + 1e-12) | (rows[:, -1] == 0.265))
    assert source.log == [dict(source.log[0], round=3, proved=False, added=rows.shape[0])]
    # a rate it proves: nothing to add
    low = VerifierCounterexamples(model, net, -50.0, max_boxes=2_000)
    assert low(w, 1).shape == (0, n + m + 2 * l + 1) and low.log[0]["proved"] is True


def test_training_without_the_verifier_when_its_budget_is_zero():
    model = load_model("problems/cstr.py")
    net = MetricNetwork.for_model(model, hidden_layers=(5,))
    s = TrainingSettings(beta=0.2, verifier_boxes=0)
    assert VerifierCounterexamples.for_training(model, net, s) is None
    made = VerifierCounterexamples.for_training(model, net, TrainingSettings(beta=0.2))
    assert made.max_boxes == 1_000_000 and made.beta == 0.2
