"""Grid sizes from the plant's dimensions: the paper example's grids, bounded ones for n = 3."""

import math
from pathlib import Path

import pytest

from ccm_casadi import run
from ccm_casadi.certificate import heldout_axis
from ccm_casadi.common_metric import CommonMetricSettings
from ccm_casadi.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent


def _sizes(name):
    scenario = load_scenario(ROOT / "problems" / f"{name}.toml")
    model = scenario.model
    return model, run.training_settings(scenario).resolved(model)


def _points(model, counts, robust=False):
    l = 2 * model.l if robust else model.l
    return counts["x"] ** model.n * counts["u"] ** model.m * counts["r"] ** l


def test_paper_example_keeps_its_grids():
    model, sizes = _sizes("paper_example")        # n = 2, m = 1, l = 2
    counts, robust = run.heldout_counts(model, sizes, 3)
    # the grids of the committed report: heldout_axis of the training counts, unchanged
    assert counts == {"x": heldout_axis(5), "u": heldout_axis(3), "r": heldout_axis(3)}
    assert counts == {"x": 16, "u": 10, "r": 10}
    assert robust == {"x": 16, "u": 10, "r": 5}
    settings = run.common_metric_settings(model)
    defaults = CommonMetricSettings()
    assert (settings.x_count, settings.r_count, settings.u_count) == (
        defaults.x_count, defaults.r_count, defaults.u_count)
    assert settings == defaults


def test_three_states_two_inputs_fit_the_budgets():
    model, sizes = _sizes("fermenter")            # n = 3, m = 2, l = 2
    assert (model.n, model.m, model.l) == (3, 2, 2)
    unbounded = heldout_axis(sizes.x_count) ** 3 * heldout_axis(sizes.u_count) ** 2 \
        * heldout_axis(sizes.r_count) ** 2
    assert unbounded > 6_000_000                   # what the fixed rule gave (6.6 M points)
    counts, robust = run.heldout_counts(model, sizes, 3)
    assert _points(model, counts) <= run.HELDOUT_POINTS
    assert _points(model, robust, robust=True) <= run.ROBUST_POINTS
    # balanced, not one axis collapsed, and still off the training nodes
    assert min(counts.values()) >= 3 and robust["r"] >= 3
    for axis, train in (("x", sizes.x_count), ("u", sizes.u_count), ("r", sizes.r_count)):
        assert math.gcd(counts[axis] - 1, train - 1) == 1
    settings = run.common_metric_settings(model)
    lattice = settings.x_count ** 3 * settings.u_count ** 2 * settings.r_count ** 2
    assert lattice <= run.SDP_POINTS * (2 / 3) ** 3
    assert settings.x_count >= 3 and settings.r_count >= 2 and settings.u_count == 2


def test_fit_counts_lowers_the_largest_axis_first_and_keeps_what_fits():
    assert run.fit_counts([(16, 2, 2, None), (10, 1, 2, None)], 10_000) == [16, 10]
    # 16² · 10 > 1000: the state axis is lowered until the grid fits (10² · 10 = 1000) ...
    assert run.fit_counts([(16, 2, 2, None), (10, 1, 2, None)], 1000) == [10, 10]
    # ... and on a tie the first axis goes first
    assert run.fit_counts([(16, 2, 2, None), (10, 1, 2, None)], 999) == [9, 10]
    # a training count of 5 (4 intervals) allows only odd numbers of intervals
    counts = run.fit_counts([(16, 3, 2, 5)], 1000)
    assert counts[0] ** 3 <= 1000 and math.gcd(counts[0] - 1, 4) == 1
    # nothing can be lowered below its floor: the floors are returned
    assert run.fit_counts([(4, 3, 4, None), (3, 2, 3, None)], 10) == [4, 3]
    # an axis of no direction does not count
    assert run.fit_counts([(7, 0, 2, None), (5, 1, 2, None)], 5) == [7, 5]


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_sdp_budget_never_exceeds_the_defaults(n):
    class Dims:
        pass
    model = Dims()
    model.n, model.m, model.l = n, 1, 2
    settings = run.common_metric_settings(model)
    assert settings.x_count <= CommonMetricSettings().x_count
    assert settings.x_count ** n * 2 * settings.r_count ** 2 <= max(
        run.SDP_POINTS * (2 / n) ** 3, 2 ** n * 2 * 2 ** 2)
