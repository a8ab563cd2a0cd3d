"""Tests of the report's text (ccm_casadi.report_sections): computed from the run, plant-neutral."""

import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import ccm_casadi.report as report
import ccm_casadi.report_figures as report_figures
import ccm_casadi.report_sections as sections
from ccm_casadi.common_metric import RateSweep
from ccm_casadi.interval import lower_text

SOURCES = [Path(m.__file__) for m in (report, sections, report_figures)]


def _sweep(beta, low=0.0, width=1e-3):
    R = np.array([[0.4, 0.4], [0.4, 0.5], [0.5, 0.5]])[:len(beta)]
    beta = np.asarray(beta, float)
    results = [SimpleNamespace(settings=SimpleNamespace(beta_low=low),
                               feasible=bool(np.isfinite(b)),
                               bracket=(b, b + width) if np.isfinite(b) else (np.nan, low),
                               solve_seconds=0.0) for b in beta]
    return RateSweep(R=R, beta=beta, is_corner=np.ones(len(beta), bool), results=results)


def test_sources_hold_no_text_of_one_plant():
    # the remnants the issue names: the CSTR's parameters, the paper's window and rates
    banned = re.compile(r"\bCSTR\b|\bDa\d?\b|paper's (window|β|scenario)|\(paper:|Gauss–Newton "
                        r"Hessian, proximal|x₁ pole")
    for path in SOURCES:
        text = path.read_text()
        assert not banned.search(text), (path.name, banned.search(text).group(0))


def test_sweep_says_where_no_constant_metric_exists():
    # the chemostat: a pair at one parameter value only, none at the others (β_SDP < 0 there)
    scenario = SimpleNamespace(true_parameter=[0.5, 0.5])
    rows = sections._sweep_rows(scenario, _sweep([0.001953125, np.nan, np.nan]))
    assert "[0.0020, 0.0020] at the 1 value(s) where a pair exists" in rows[0]
    assert "below 0 at the other 2" in rows[0]
    assert "brackets at most 0.0010 wide" in rows[0]
    assert "below 0 (no constant metric reaches β = 0)" in rows[1]
    every = sections._sweep_rows(scenario, _sweep([0.21, 0.3, 0.49]))
    assert "| [0.2100, 0.4900]; bisection" in every[0] and "| 0.4900 |" in every[1]
    none = sections._sweep_rows(scenario, _sweep([np.nan, np.nan, np.nan], low=-1.0))
    assert "below -1 at every value" in none[0]


def test_sweep_counts_feasible_values():
    sweep = _sweep([0.1, np.nan, 0.3], width=2e-3)
    assert sweep.feasible_count == 2
    assert sweep.beta_range == (0.1, 0.3)
    assert sweep.resolution == pytest.approx(2e-3)
    assert sweep.beta_low == 0.0
    block = report._sweep_block(sweep)
    assert block["beta_sdp_feasible"] == [2, 3]
    assert [v["beta"] for v in block["beta_sdp_values"]] == [0.1, None, 0.3]


@pytest.mark.parametrize("hessian, words", [
    ("gauss-newton", "one IPOPT solve per round with a damped Gauss–Newton Hessian"),
    ("limited-memory", "limited-memory (L-BFGS) Hessian"),
    ("proximal", "a proximal outer loop")])
def test_training_paragraph_follows_the_settings(hessian, words):
    settings = {"hessian": hessian, "epsilon": 1e-3, "beta_margin": 0.005, "beta_relaxed": None,
                "x_count": 4, "u_count": 2, "r_count": 3}
    log = {"settings": settings, "dropped": 7, "rounds": [], "seconds": 1.0, "converged": True}
    ctx = SimpleNamespace(scenario=SimpleNamespace(model=SimpleNamespace(n=3, m=2, l=1)),
                          training_log=log,
                          network=SimpleNamespace(hidden_layers=[4], n_weights=10, m_floor=0.1))
    text = "\n".join(sections.training(ctx))
    assert words in text
    assert "4^3 states × 2^2 inputs × 3^1 parameters" in text
    assert "cross-parameter" not in text  # no robust rate was trained
    assert "7 of the initial grid points" in text
    assert ("proximal" in text) == (hessian == "proximal")


def test_training_lists_the_verifiers_answers_only_when_it_was_asked():
    settings = {"hessian": "gauss-newton", "epsilon": 1e-3, "beta_margin": 0.005, "beta": 0.26,
                "beta_relaxed": None, "x_count": 4, "u_count": 2, "r_count": 3}
    log = {"settings": settings, "dropped": 0, "rounds": [], "seconds": 1.0, "converged": True}
    ctx = SimpleNamespace(scenario=SimpleNamespace(model=SimpleNamespace(n=2, m=1, l=2)),
                          training_log=log,
                          network=SimpleNamespace(hidden_layers=[4], n_weights=10, m_floor=0.1))
    before = "\n".join(sections.training(ctx))
    assert "verifier" not in before                # a log of a pair trained before it was asked
    log["verifier"] = [
        {"round": 9, "proved": False, "verified_beta": 0.229, "falsified_worst": 0.27751,
         "boxes": 300000, "added": 254, "seconds": 88.0, "stopped": "budget"},
        {"round": 10, "proved": True, "verified_beta": 0.26000076, "falsified_worst": 0.27751,
         "boxes": 215820, "added": 0, "seconds": 52.0, "stopped": "target proved"}]
    text = "\n".join(sections.training(ctx))
    assert text.startswith(before.rstrip("\n"))
    assert "whether β = 0.26 is proved" in text
    # a proved bound rounded down, a sampled worst rate rounded up (to nearest: 0.2775)
    assert "| 9 | no | 0.2290 | 0.2776 | 300000 | 254 | 88 |" in text
    assert "| 10 | yes | 0.2600 | 0.2776 | 215820 | 0 | 52 |" in text


def test_robust_shortfall_names_the_designed_rate():
    model = SimpleNamespace(n=2, m=1, l=2, state_names=["a", "b"], input_names=["u"],
                            parameter_names=["p", "q"])
    scenario = SimpleNamespace(model=model, beta=0.3, beta_relaxed=0.2)
    cert = SimpleNamespace(points=10, held=10, fraction=1.0, excluded=0, worst_rate=0.31,
                           worst_point={"x": [0, 0], "u": [0], "r": [1, 1]})
    robust = SimpleNamespace(points=5, beta_robust=0.15,
                             worst_point={"x": [0, 0], "u": [0], "r": [1, 1], "r_hat": [2, 2]})
    ctx = SimpleNamespace(scenario=scenario, summary={"beta_run": 0.3}, cert=cert,
                          cert_true=cert, robust=robust, counts={"x": 5, "u": 3, "r": 4},
                          robust_counts={"r": 3}, has_heat=False,
                          training_log={"settings": {"x_count": 2, "u_count": 2,
                                                     "r_count": 2}})
    text = "\n".join(sections.sampled_check(ctx))
    assert "falls short of the designed β_ℓ = 0.2" in text
    assert "(designed β_ℓ = 0.2)" in text
    assert "paper" not in text


def test_rate_ratio_bounds_come_from_proved_bounds_and_worst_points():
    """Found by a review: the ratio of two proved lower bounds was called verified; it
    bounds nothing. The ratio of the minima lies between proved / worst and worst / proved."""
    common = {"verified_beta": 0.2, "falsified_worst": 0.21}
    lower, upper = report._verified_ratio({"verified_beta": 0.26, "falsified_worst": 0.27,
                                           "common_metric": common})
    assert lower == pytest.approx(0.26 / 0.21) and upper == pytest.approx(0.27 / 0.2)
    for block in (None, {"verified_beta": 0.26}, {"verified_beta": -np.inf,
                                                  "common_metric": common},
                  {"verified_beta": 0.26, "common_metric": {"verified_beta": -0.1}}):
        assert report._verified_ratio(block) is None
    assert sections._floor3(1.2869) == "1.286" and sections._ceil3(1.3431) == "1.344"


@pytest.mark.parametrize("vrr, srr, words", [
    (1.3, 1.4, "over the *constant* common metric here is in what is proved (the ratio of "
               "the two minimum rates is provably at least 1.300)"),
    (None, 1.4, "in the sampled rates only (sampled rate ratio 1.400; no proved ratio"),
    (None, 0.9, "common metric is 0.900 and its proved one —: no advantage")])
def test_comparison_remarks_call_a_ratio_verified_only_when_it_is(vrr, srr, words):
    summary = {"common_metric": {"observed_rate_ratio": 1.0, "iae_ratio": None,
                                 "verified_rate_ratio": vrr, "sampled_rate_ratio": srr}}
    summary["plant_at_setpoint"] = {"controllability": 1.0}
    text = " ".join(sections._comparison_remarks(SimpleNamespace(summary=summary, common={})))
    assert words in text and "certified" not in text


@pytest.mark.parametrize("common, worst, pair, words", [
    (-0.23, 0.03, -0.99, "neither proves contraction, so they are not compared"),
    (-0.23, 0.03, -np.inf, "neither proves contraction"),
    (0.20, 0.21, -np.inf, "Its proved rate is **higher** than the learned pair's (-inf)"),
    (0.20, 0.21, 0.26, "the pair provably beats it"),
    (0.10, 0.30, 0.26, None),                   # the pair's bound is below its worst point
    (0.050986, 0.06, 0.2, "proved 0.0509, worst"),   # a bound is written rounded down
])
def test_common_metric_is_compared_only_where_a_bound_proves_contraction(common, worst, pair,
                                                                         words):
    text = sections._common_verified("constant common metric",
                                     {"verified_beta": common, "falsified_worst": worst,
                                      "boxes": 10}, pair)
    assert text.startswith("The constant common metric, verified by the same verifier: "
                           f"proved {lower_text(common)}, worst")
    if words is None:
        assert "provably" not in text and "higher" not in text and "Neither" not in text
    else:
        assert words in text


def test_versions_lists_extra_modules_and_writes_one_line():
    import pytest as installed

    v = report.versions("pytest", "no_such_module_xyz")
    assert v["ccm_casadi"] and v["casadi"] and v["no_such_module_xyz"] == "not installed"
    assert v["pytest"] == installed.__version__
    line = report.versions_text(v)
    assert line.startswith(f"python {v['python']}, ccm_casadi {v['ccm_casadi']}, ")
    assert line.endswith(f"; {v['platform']}") and "no_such_module_xyz not installed" in line
    assert report.versions_text({"numpy": "2.0"}) == "numpy 2.0"


def test_verified_table_rounds_bounds_down_and_worst_points_and_gaps_up():
    block = {"verified_beta": 0.262371, "falsified_worst": 0.267414, "gap": 0.005043,
             "boxes": 146614, "boxes_per_second": 6931.0, "seconds": 21.0,
             "stopped": "tolerance"}
    c = {"workers": 2, "nominal": block, "verified_beta": 0.262371,
         "falsified_worst": 0.267414, "falsified_point": {"x": [1.1, -0.1]}}
    ctx = SimpleNamespace(scenario=SimpleNamespace(beta=0.26, beta_relaxed=None),
                          summary={"certificate": c})
    text = "\n".join(sections.verified_certificate(ctx))
    # to nearest these would read 0.2624, 0.2674 and 0.0050
    assert "| nominal (r̂ = r) | **0.2623** | 0.2675 at x = [1.1, -0.1] | 0.0051 |" in text
    assert "rounded down, worst points and gaps rounded up" in text


@pytest.mark.parametrize("unmatched", [0.0, 0.71])
def test_lemma_paragraph_writes_the_verified_robust_rate_rounded_down(unmatched):
    lb = {"run": "estimator off", "beta_robust": 0.2124804398, "beta_robust_is": "verified",
          "final": 0.0863, "final_distance": 0.0307, "held": True}
    ctx = SimpleNamespace(summary={"lemma1_bound": lb,
                                   "plant_at_setpoint": {"unmatched": unmatched}})
    text = "".join(sections.lemma(ctx))
    # to nearest this would read 0.2125, above the proved bound
    assert "the verified robust rate β_ℓ ≥ 0.2124 and" in text
    assert "0.2125" not in text


@pytest.mark.parametrize("affine_worst, words", [
    (0.2692, "worst point found at 0.2692, not below the learned pair's 0.2678 (both sampled; "
             "its proved bound: nothing proved within 200000 boxes)"),
    (0.2600, None)])
def test_a_state_dependent_common_metric_not_behind_the_pair_is_said(affine_worst, words):
    """Found by a review: the report named the pair's advantage over the constant metric
    alone while the affine common metric's worst point found was above the pair's."""
    block = {"falsified_worst": 0.26775,
             "affine_metric": {"verified_beta": -np.inf, "falsified_worst": affine_worst,
                               "boxes": 200000}}
    text = " ".join(sections._affine_remark(block))
    assert (words in text) if words else text == ""
