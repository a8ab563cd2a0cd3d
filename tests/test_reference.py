"""Tests of the equilibrium reference generator on the CSTR and on toy models."""

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from ccm_casadi.errors import ConfigError
from ccm_casadi.model import Model, load_model
from ccm_casadi.reference import (
    ReferenceGenerator,
    ReferenceSettings,
    check_feasible,
)

ROOT = Path(__file__).resolve().parents[1]
TRUE_DA = np.array([1.25, 1.375])
WRONG_DA = np.array([2.50, 1.522])


@pytest.fixture(scope="module")
def cstr():
    return load_model(ROOT / "problems" / "cstr.py")


@pytest.fixture(scope="module")
def generator(cstr):
    return ReferenceGenerator(cstr, weights=[0.0, 1.0])


def x1_equilibrium(x2, da1):
    """Closed form of the CSTR's concentration at equilibrium: 0.01 x1 = 0.1 Da1 (1-x1) E."""
    a = 10.0 * da1 * np.exp(0.8 * x2 / (0.8 + x2))
    return a / (1.0 + a)


def equilibrium_residual(model, x, u, r):
    return float(np.max(np.abs(np.array(model.step(x, u, r)).ravel() - x)))


def test_equilibrium_for_estimates_in_the_box(cstr, generator):
    rng = np.random.default_rng(0)
    box = cstr.parameter_box
    for r in rng.uniform(box[:, 0], box[:, 1], size=(8, 2)):
        for sp in ((0.936, 0.2), (0.94, 0.3), (0.5, 0.7)):
            res = generator.solve(sp, r)
            assert res.success, res.message
            assert res.residual < 1e-10
            assert equilibrium_residual(cstr, res.x_ref, res.u_ref, r) < 1e-10
            assert cstr.contains_state(res.x_ref) and np.all(np.abs(res.u_ref) <= 1.0)
            assert res.x_ref[1] == pytest.approx(sp[1], abs=1e-9)  # held state


def test_paper_setpoints_at_true_parameter(cstr, generator):
    res = generator.solve((0.936, 0.2), TRUE_DA)
    assert res.success
    # the model's equilibrium at x2 = 0.2 is 0.936179 (closed form); the paper's
    # setpoint 0.936 is its rounding
    assert res.x_ref[0] == pytest.approx(x1_equilibrium(0.2, 1.25), abs=1e-10)
    assert res.x_ref[0] == pytest.approx(0.936, abs=3e-4)
    assert res.x_ref[1] == pytest.approx(0.2, abs=1e-10)
    res = generator.solve((0.940, 0.3), TRUE_DA)
    assert res.success
    assert res.x_ref[0] == pytest.approx(0.9396, abs=5e-5)
    assert res.x_ref[0] == pytest.approx(x1_equilibrium(0.3, 1.25), abs=1e-10)
    assert res.x_ref[1] == pytest.approx(0.3, abs=1e-10)
    assert res.residual < 1e-10


def test_wrong_estimate_gives_offset_reference(generator):
    right = generator.solve((0.936, 0.2), TRUE_DA)
    wrong = generator.solve((0.936, 0.2), WRONG_DA)
    assert right.success and wrong.success
    assert wrong.x_ref[0] == pytest.approx(x1_equilibrium(0.2, 2.50), abs=1e-10)
    assert abs(wrong.x_ref[0] - right.x_ref[0]) > 0.02
    assert abs(wrong.u_ref[0] - right.u_ref[0]) > 1e-3


def test_setpoint_outside_box_gives_closest_boundary_equilibrium(cstr, generator):
    res = generator.solve((0.9, 1.5), TRUE_DA)
    assert res.success
    assert res.x_ref[1] == pytest.approx(cstr.state_box[1, 1], abs=1e-9)
    assert res.distance == pytest.approx(0.4, abs=1e-8)


def test_infeasible_input_box_gives_failure_not_exception(cstr):
    narrow = Model(dynamics=cstr.dynamics, state_box=cstr.state_box, input_box=[[0.5, 1.0]],
                   parameter_box=cstr.parameter_box, dt=cstr.dt, name="cstr-narrow-input")
    gen = ReferenceGenerator(narrow, weights=[0.0, 1.0])
    res = gen.solve((0.936, 0.2), TRUE_DA)
    assert not res.success
    assert "no feasible equilibrium" in res.message
    assert np.all(np.isnan(res.x_ref)) and np.all(np.isnan(res.u_ref))
    assert gen.last_feasible is None
    report = check_feasible(narrow, (0.936, 0.2), TRUE_DA, weights=[0.0, 1.0])
    assert not report.feasible
    assert "no feasible equilibrium" in report.message


def test_toy_model_without_equilibrium():
    toy = Model(dynamics=lambda x, r: (x + r[0], ca.SX(1, 1)), state_box=[[-1.0, 1.0]],
                input_box=[[-1.0, 1.0]], parameter_box=[[0.5, 1.0]], dt=1.0, name="drift")
    gen = ReferenceGenerator(toy, settings=ReferenceSettings(max_iter=50))
    res = gen.solve([0.0], [0.7])
    assert not res.success
    assert res.message


def test_failure_keeps_last_feasible_warm_start(generator):
    generator.reset()
    good = generator.solve((0.94, 0.3), TRUE_DA)
    assert good.success
    bad = generator.solve((np.nan, 0.3), TRUE_DA)
    assert not bad.success and "not finite" in bad.message
    assert generator.last_feasible is good
    again = generator.solve((0.94, 0.3), TRUE_DA)
    assert again.success and again.iterations <= good.iterations


def test_check_feasible_with_held_tolerance(cstr, generator):
    ok = generator.check_feasible((0.936, 0.2), TRUE_DA, held_tolerance=1e-8)
    assert ok.feasible and ok.held_error < 1e-8
    unreachable = check_feasible(cstr, (0.5, 0.2), TRUE_DA, weights=[1.0, 1.0],
                                 held_tolerance=1e-3)
    assert not unreachable.feasible and "misses the held states" in unreachable.message
    assert unreachable.result.success  # an equilibrium exists, it is just far away


def test_bad_weights_rejected(cstr):
    for weights in ([0.0, 0.0], [1.0], [-1.0, 1.0], [np.nan, 1.0]):
        with pytest.raises(ConfigError):
            ReferenceGenerator(cstr, weights=weights)


def test_an_estimate_outside_the_parameter_box_is_flagged(cstr, generator):
    """Found by a review: the controller flagged r̂ outside ℛ, the reference generator not."""
    inside = generator.solve((0.936, 0.2), TRUE_DA)
    assert inside.success and not inside.outside_box
    below = np.array([1.0, 1.375])  # Da1 below the box's 1.15
    assert not cstr.contains_parameter(below)
    res = generator.solve((0.936, 0.2), below)
    assert res.success and res.outside_box
    assert equilibrium_residual(cstr, res.x_ref, res.u_ref, below) < 1e-10
    assert not generator.solve((0.936, 0.2), [np.nan, 1.0]).outside_box  # a failure: no flag
