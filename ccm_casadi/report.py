"""Report of a scenario run: ``report.md``, PNG figures and ``summary.json``.

Only this module and its two helpers write files (the numerical modules return
plain data). The work is split in three:

* **analysis** — :func:`analyse_run` computes every figure of merit of the runs
  (true references, tracking metrics, the sampled rate map, the plant at the
  last setpoint, the Lemma 1 bound, the noise block) into a
  :class:`RunAnalysis`; :func:`loop_metrics`, :func:`plant_at_setpoint` and
  :func:`lemma1_bound` are its parts;
* **figures and logs** — :mod:`ccm_casadi.report_figures`;
* **text** — :mod:`ccm_casadi.report_sections`, one function per section of
  ``report.md``, every sentence built from the run or from the scenario's
  optional ``[report] notes``.

:func:`write_report` runs the three and writes ``summary.json``.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from . import report_figures as figures
from .certificate import box_grid, contraction_rates
from .reference import ReferenceGenerator
from .report_sections import ReportContext, render

__all__ = ["loop_metrics", "lemma1_bound", "plant_at_setpoint", "RateMap", "RunAnalysis",
           "analyse_run", "write_report", "versions", "versions_text"]


def versions(*extra: str) -> dict:
    """Python, the package, its core dependencies and the platform, for a report's header.

    Parameters
    ----------
    *extra : str
        Names of further installed distributions to list (e.g. ``"torch"``,
        ``"dask"``), read from their metadata without importing them; one that
        is not installed is listed as ``"not installed"``.

    Returns
    -------
    dict
        Name to version string.
    """
    from importlib import metadata

    import casadi
    import clarabel
    import cvxpy
    import matplotlib as mpl
    import scipy

    from . import __version__
    out = {"python": platform.python_version(), "ccm_casadi": __version__,
           "casadi": casadi.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
           "cvxpy": cvxpy.__version__, "clarabel": getattr(clarabel, "__version__", "?"),
           "matplotlib": mpl.__version__, "platform": platform.platform()}
    for name in extra:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def versions_text(v: dict) -> str:
    """:func:`versions` as one line: ``"python 3.11.7, ccm_casadi 0.1.0, …; Linux-…"``.

    Parameters
    ----------
    v : dict
        What :func:`versions` returned (its ``platform``, if any, comes last).

    Returns
    -------
    str
        The line.
    """
    parts = [f"{k} {val}" for k, val in v.items() if k != "platform"]
    return ", ".join(parts) + (f"; {v['platform']}" if "platform" in v else "")


def _true_references(scenario) -> np.ndarray:
    """Reference of the setpoint in force at each step, with the true parameter."""
    gen = ReferenceGenerator(scenario.model, weights=scenario.reference_weights)
    per_sp = {sp.step: gen.solve(sp.x, scenario.true_parameter).x_ref for sp in scenario.setpoints}
    out = np.zeros((scenario.steps + 1, scenario.model.n))
    current = per_sp[scenario.setpoints[0].step]
    for k in range(scenario.steps + 1):
        if k in per_sp:
            current = per_sp[k]
        out[k] = current
    return out


def loop_metrics(scenario, loop, x_true_ref) -> dict:
    """Tracking figures of merit of one closed-loop run.

    Parameters
    ----------
    scenario : Scenario
        The scenario that was run.
    loop : ClosedLoopResult
        Its log.
    x_true_ref : ndarray, shape (K + 1, n)
        Reference with the true parameter for the setpoint in force at each step.

    Returns
    -------
    dict
        ``iae`` (integral of absolute error to the true reference, state units ×
        time unit), ``settling_step`` and ``settling_time`` (to 1 % of the last
        setpoint change, ``None`` if never), ``observed_ratio`` (median
        ``d_{k+1}/d_k`` after the last setpoint change while ``d > 1e-6``),
        ``observed_rate`` (``1 − ratio²``) and ``final_error``.
    """
    dt = scenario.model.dt
    err = np.linalg.norm(loop.x - x_true_ref, axis=1)
    iae = float(np.sum(np.abs(loop.x - x_true_ref)) * dt)
    last = scenario.setpoints[-1].step
    if len(scenario.setpoints) > 1:
        change = np.linalg.norm(x_true_ref[last] - x_true_ref[max(last - 1, 0)])
    else:
        change = np.linalg.norm(x_true_ref[0] - loop.x[0])
    tol = 0.01 * change
    settle = None
    for k in range(last, loop.x.shape[0]):
        if np.all(err[k:] <= tol):
            settle = k - last
            break
    d = loop.distance
    sel = [k for k in range(last, len(d) - 1) if d[k] > 1e-6 and d[k + 1] > 0 and
           not loop.saturated[k]]
    ratio = float(np.median(d[[k + 1 for k in sel]] / d[sel])) if sel else float("nan")
    return {"iae": iae, "settling_step": settle,
            "settling_time": None if settle is None else settle * dt,
            "observed_ratio": ratio, "observed_rate": 1 - ratio ** 2 if sel else float("nan"),
            "final_error": float(err[-1])}


def _rate_map(batch, model, counts, grid=9):
    """Worst sampled rate per parameter value over the held-out states and inputs."""
    from .certificate import grid_product, successor_inside
    Rg = box_grid(model.parameter_box, grid)
    X, U = grid_product(box_grid(model.state_box, counts["x"]),
                        box_grid(model.input_box, counts["u"]))
    out = np.zeros(len(Rg))
    for i, r in enumerate(Rg):
        R = np.tile(r, (X.shape[0], 1))
        keep = successor_inside(model, X, U, R)
        out[i] = contraction_rates(batch, model, X[keep], U[keep], R[keep]).min()
    return Rg, out


def plant_at_setpoint(scenario, true_ref) -> dict:
    """Facts of the linearised plant at the last setpoint, with the true parameter.

    Parameters
    ----------
    scenario : Scenario
        The scenario.
    true_ref : ReferenceResult
        Reference ``(x*, u*)`` of the last setpoint with the true parameter.

    Returns
    -------
    dict
        ``eigenvalues`` of ``A`` (as ``[re, im]`` pairs), ``slowest`` (largest
        modulus), ``controllability`` (smallest over largest singular value of
        ``[B, AB, …, Aⁿ⁻¹B]``) and ``unmatched`` (the part of ``∂x+/∂r`` outside
        the range of ``B``, relative: 0 when an input can absorb any parameter
        error, the matched case of the paper's Lemma 1).
    """
    model = scenario.model
    x, u = np.asarray(true_ref.x_ref, float), np.asarray(true_ref.u_ref, float)
    r = np.asarray(scenario.true_parameter, float)
    _, A, B = (np.array(v) for v in model.linearisation(x, u, r))
    xs, us, rs = ca.SX.sym("x", model.n), ca.SX.sym("u", model.m), ca.SX.sym("r", model.l)
    Jr = np.array(ca.Function("jr", [xs, us, rs], [ca.jacobian(model.step(xs, us, rs), rs)])(
        x, u, r))
    ctrb = np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(model.n)])
    sv = np.linalg.svd(ctrb, compute_uv=False)
    outside = Jr - B @ np.linalg.lstsq(B, Jr, rcond=None)[0]
    eig = np.linalg.eigvals(A)
    return {"eigenvalues": [[float(e.real), float(e.imag)] for e in eig],
            "slowest": float(np.max(np.abs(eig))),
            "controllability": float(sv[-1] / sv[0]) if sv[0] > 0 else 0.0,
            "unmatched": float(np.linalg.norm(outside) / max(np.linalg.norm(Jr), 1e-300))}


def lemma1_bound(scenario, loop, batch, beta, x_count: int = 16) -> np.ndarray:
    """A bound in the manner of the paper's Lemma 1 along a run with a fixed estimate.

    Lemma 1 bounds the disturbance by ``‖g‖ ‖u* − û*‖``, which presumes that an
    input ``u*`` makes the *same* reference state feasible for the true plant
    (matched uncertainty). Where the parameter enters rows that ``g`` does not
    reach (unmatched uncertainty) no such input exists, so this function
    evaluates the general form: the reference is a trajectory of the true plant
    up to the mismatch ``w_k = x*_{k+1} − f(r, x*_k) − g(r, x*_k) û*_k``, and

        b_{k+1} = (1 − β)^{1/2} b_k + sqrt(α₂) ‖w_k‖,   b_0 = d_0,

    with ``β`` the rate at which the metric of ``r̂`` contracts the plant at
    ``r`` (the robust rate ``β_ℓ`` of Proposition 1) and ``α₂`` the largest
    eigenvalue of ``M(·, r̂)`` over a state grid. A setpoint change restarts the
    bound at the distance measured then. Valid while ``r̂`` is constant.

    Parameters
    ----------
    scenario : Scenario
        The scenario that was run.
    loop : ClosedLoopResult
        Its log (with a constant estimate).
    batch : callable
        Batch evaluator of the metric the run used.
    beta : float
        Rate at which the metric contracts the true plant.
    x_count : int
        Points per state direction of the grid for ``α₂``.

    Returns
    -------
    ndarray, shape (K,)
        The bound at every step.
    """
    model = scenario.model
    X = box_grid(model.state_box, x_count)
    r_true = np.asarray(scenario.true_parameter, float)
    M, _ = batch(X, np.tile(loop.estimate[0], (X.shape[0], 1)))
    alpha2 = float(np.max(np.linalg.eigvalsh(M)[:, -1]))
    changes = {sp.step for sp in scenario.setpoints}
    K = loop.u.shape[0]
    bound = np.zeros(K)
    bound[0] = loop.distance[0]
    for k in range(K - 1):
        if k + 1 in changes:
            bound[k + 1] = loop.distance[k + 1]
            continue
        w = loop.x_ref[k + 1] - np.array(model.step(loop.x_ref[k], loop.u_ref[k],
                                                     r_true)).ravel()
        bound[k + 1] = np.sqrt(1 - beta) * bound[k] + np.sqrt(alpha2) * np.linalg.norm(w)
    return bound


def _noise_block(scenario, loop, x_true_ref, study=None) -> dict:
    """Tracking bound under measurement noise (second half of the run), spread of the estimate."""
    K = loop.x.shape[0]
    start = K // 2
    err = np.linalg.norm(loop.x - x_true_ref, axis=1)
    r = np.asarray(scenario.true_parameter, float)
    rel = np.max(np.abs(loop.estimate[start:] - r) / np.abs(r), axis=1)
    block = {"measurement_std": np.asarray(scenario.noise_std).tolist(),
             "noise_seed": scenario.noise_seed, "bound_window_start_step": int(start),
             "tracking_bound": float(err[start:].max()),
             "estimate_relative_error_max_in_window": float(rel.max()),
             "estimate_relative_error_final": float(rel[-1]),
             "estimate_relative_error_final_per_parameter":
                 (np.abs(loop.estimate[-1] - r) / np.abs(r)).tolist()}
    all_rel = np.max(np.abs(loop.estimate - r) / np.abs(r), axis=1)
    outside = np.flatnonzero(all_rel > 0.02)
    last_outside = int(outside[-1]) if outside.size else -1
    block["estimate_within_2pct_from_step"] = (last_outside + 1 if last_outside + 1 < all_rel.size
                                               else None)
    if study is not None:
        finals = np.asarray(study["final_estimates"], float)
        worst = np.max(np.abs(finals - r) / np.abs(r), axis=1)
        crb_std = np.sqrt(np.diag(study["cramer_rao_covariance"]))
        full = np.asarray(study["full_information_estimate"], float)
        block["realisations"] = {
            "seeds": list(study["seeds"]), "final_estimates": finals.tolist(),
            "final_relative_error": worst.tolist(),
            "median_final_relative_error": float(np.median(worst)),
            "within": {f"{p}%": float(np.mean(worst <= p / 100)) for p in (1, 2, 5)},
            "estimator_failures": int(study["estimator_failures"]),
            "rms_relative_error_per_parameter":
                np.sqrt(np.mean(((finals - r) / r) ** 2, axis=0)).tolist()}
        block["cramer_rao"] = {
            "covariance": np.asarray(study["cramer_rao_covariance"]).tolist(),
            "std_relative": (crb_std / np.abs(r)).tolist(),
            "run_error_in_std": (np.abs(loop.estimate[-1] - r) / crb_std).tolist()}
        block["full_information"] = {
            "estimate": full.tolist(), "success": bool(study["full_information_success"]),
            "relative_error": float(np.max(np.abs(full - r) / np.abs(r))),
            "relative_difference_to_run": float(np.max(np.abs(full - loop.estimate[-1])
                                                       / np.abs(r)))}
    return block


def _verified(verification, key) -> float:
    """A verified figure of the pair, NaN when the run did not verify."""
    if verification is None or key not in verification["pair"]:
        return float("nan")
    return float(verification["pair"][key])


def _certificate_block(verification) -> dict | None:
    """``summary.json``'s ``certificate``: verified and falsified rates, their points, costs."""
    if verification is None:
        return None
    pair = verification["pair"]
    keys = ("verified_beta", "verified_beta_relaxed", "falsified_worst", "falsified_point",
            "falsified_worst_relaxed", "falsified_point_relaxed", "boxes", "evaluations",
            "seconds", "consistent", "reused")
    block = {k: pair[k] for k in keys if k in pair}
    block["workers"] = verification.get("workers")
    for name in ("nominal", "robust"):
        if name in pair:
            d = pair[name]
            block[name] = {k: d[k] for k in (
                "verified_beta", "falsified_worst", "gap", "boxes", "frontier", "discharged",
                "rounds", "seconds", "stopped", "boxes_per_second") if k in d}
    for name in ("common", "affine"):
        if name in verification:
            c = verification[name]
            block[f"{name}_metric"] = {k: c.get(k) for k in (
                "verified_beta", "verified_beta_relaxed", "falsified_worst", "boxes", "seconds")}
    return block


def _verified_ratio(block) -> tuple | None:
    """Sound bounds of the ratio of the two metrics' minimum rates: ``(lower, upper)``.

    The ratio is ``β*_pair / β*_common`` of the minimum nominal rates over the
    continuous domain. The verifier proves ``β*_pair ≥ verified_beta`` and the
    falsifier's worst point found is a rate, so ``β*_common ≤ falsified_worst``:
    ``lower = pair's proved β / common's worst point found`` and, likewise,
    ``upper = pair's worst point found / common's proved β``. ``None`` unless
    both proved bounds are positive (a ratio of rates that may be ≤ 0 says
    nothing). A ratio of the two proved bounds alone would bound nothing.
    """
    if not block or not block.get("common_metric"):
        return None
    common = block["common_metric"]
    mine, theirs = block.get("verified_beta"), common.get("verified_beta")
    if mine is None or theirs is None or not (mine > 0 and theirs > 0):
        return None
    return (float(mine) / float(common["falsified_worst"]),
            float(block["falsified_worst"]) / float(theirs))


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


@dataclass
class RateMap:
    """Worst sampled rate of the learned pair at each value of a parameter lattice.

    Attributes
    ----------
    R : ndarray, shape (P, l)
        Parameter values (a lattice of the box).
    rates : ndarray, shape (P,)
        Smallest rate over the held-out states and inputs at each value
        (transitions whose successor leaves the state box left out).
    """

    R: np.ndarray
    rates: np.ndarray


@dataclass
class RunAnalysis:
    """Figures of merit of a scenario run, computed before anything is written.

    Attributes
    ----------
    x_true_ref : ndarray, shape (K + 1, n)
        Reference of the setpoint in force at each step, with the true parameter.
    metrics_on, metrics_off : dict
        :func:`loop_metrics` of the runs with the estimator on and off.
    metrics_common : dict or None
        :func:`loop_metrics` of the common metric's run, if it ran.
    rate_map : RateMap
        Worst sampled rate per parameter value.
    plant : dict
        :func:`plant_at_setpoint`.
    lemma : ndarray or None
        :func:`lemma1_bound` along the run with the estimator off (only when the
        verified robust rate is positive and that run's estimate is constant).
    lemma_summary : dict or None
        Its figures for ``summary.json`` (``final``, ``held``, …).
    noise : dict or None
        Tracking bound and estimate spread under measurement noise (only when
        the scenario has noise).
    """

    x_true_ref: np.ndarray
    metrics_on: dict
    metrics_off: dict
    metrics_common: dict | None
    rate_map: RateMap
    plant: dict
    lemma: np.ndarray | None
    lemma_summary: dict | None
    noise: dict | None


def analyse_run(scenario, loop, loop_off, loop_common, batch, counts, true_ref,
                beta_robust: float, noise_study=None) -> RunAnalysis:
    """Every figure of merit the report shows about the runs.

    Parameters
    ----------
    scenario : Scenario
        The scenario that was run.
    loop, loop_off : ClosedLoopResult
        Runs with the estimator on and off.
    loop_common : ClosedLoopResult or None
        Run with the common metric.
    batch : callable
        Batch evaluator of the learned pair.
    counts : dict
        Held-out grid sizes (``x``, ``u``) of the certificate; the rate map uses
        ``max(9, x // 2)`` states and ``u`` inputs per direction.
    true_ref : ReferenceResult
        Reference of the last setpoint with the true parameter.
    beta_robust : float
        Verified robust rate (NaN without a verification), for the Lemma 1 bound.
    noise_study : dict, optional
        Final estimates over further noise realisations and the Cramér–Rao bound.

    Returns
    -------
    RunAnalysis
    """
    x_true_ref = _true_references(scenario)
    R, rates = _rate_map(batch, scenario.model, {"x": max(9, counts["x"] // 2),
                                                 "u": counts["u"]})
    lemma, lemma_summary = None, None
    if (np.isfinite(beta_robust) and beta_robust > 0
            and np.all(loop_off.estimate == loop_off.estimate[0])):
        lemma = lemma1_bound(scenario, loop_off, batch, beta_robust)
        lemma_summary = {
            "run": "estimator off", "beta_robust": beta_robust, "beta_robust_is": "verified",
            "final": float(lemma[-1]), "final_distance": float(loop_off.distance[-1]),
            "held": bool(np.all(loop_off.distance <= lemma * (1 + 1e-9) + 1e-12))}
    noisy = bool(np.any(np.asarray(scenario.noise_std) > 0))
    return RunAnalysis(
        x_true_ref=x_true_ref, metrics_on=loop_metrics(scenario, loop, x_true_ref),
        metrics_off=loop_metrics(scenario, loop_off, x_true_ref),
        metrics_common=(None if loop_common is None
                        else loop_metrics(scenario, loop_common, x_true_ref)),
        rate_map=RateMap(R=R, rates=rates), plant=plant_at_setpoint(scenario, true_ref),
        lemma=lemma, lemma_summary=lemma_summary,
        noise=_noise_block(scenario, loop, x_true_ref, noise_study) if noisy else None)


# ------------------------------------------------------------------ summary.json
def _training_block(training_log, network) -> dict:
    return {"points": training_log["points"], "parameters": network.n_weights,
            "rounds": len(training_log["rounds"]), "seconds": training_log["seconds"],
            "solver_status": training_log["solver_status"],
            "converged": training_log["converged"],
            "reused": training_log.get("reused", False),
            # [design] seeds: the seed kept and every candidate's falsified rates
            **({"seed": training_log["seed"], "candidates": training_log["candidates"]}
               if training_log.get("candidates") else {})}


def _closed_loop_block(scenario, loop, loop_off, true_ref, m_on) -> dict:
    r_true = np.asarray(scenario.true_parameter, float)
    rel = np.abs(loop.estimate - r_true) / np.abs(r_true)
    within = np.flatnonzero(np.max(rel, axis=1) <= 0.01)
    return {
        "final_state": loop.x[-1].tolist(),
        "final_error_to_true_setpoint": float(np.linalg.norm(loop.x[-1] - true_ref.x_ref)),
        "final_estimate": loop.estimate[-1].tolist(), "true_parameter": r_true.tolist(),
        "estimate_relative_error": float(np.max(rel[-1])),
        "first_step_estimate_within_1pct": int(within[0]) if within.size else None,
        "estimator_off_final_error": float(np.linalg.norm(loop_off.x[-1] - true_ref.x_ref)),
        "iae": m_on["iae"], "settling_time": m_on["settling_time"],
        "observed_ratio": m_on["observed_ratio"]}


def _timing_block(loop) -> dict:
    tm = loop.timing_ms
    return {"geodesic_median": float(np.nanmedian(tm["geodesic"])),
            "mhe_median": float(np.nanmedian(tm["mhe"])) if np.any(
                np.isfinite(tm["mhe"])) else None,
            "reference_median": float(np.nanmedian(tm["reference"])),
            "control_step_median": float(np.nanmedian(tm["control_step"]))}


def _sweep_block(sweep) -> dict:
    return {"beta_sdp_range": [float(v) for v in sweep.beta_range],
            "beta_sdp_feasible": [sweep.feasible_count, int(len(sweep.beta))],
            "beta_sdp_beta_low": sweep.beta_low,
            "beta_sdp_values": [{"r": r.tolist(), "beta": float(b) if np.isfinite(b) else None}
                                for r, b in zip(sweep.R, sweep.beta, strict=True)]}


def _common_block(common, cert, analysis: RunAnalysis) -> dict:
    res, sweep, ccert = common["result"], common["sweep"], common["certificate"]
    # sampled, like for like: both metrics' worst rates on the same held-out grid of the box
    theirs = ccert.worst_rate if ccert else float(res.beta)
    block = {"beta_common": float(res.beta), "beta_sdp_range": None,
             "beta_common_heldout_worst": ccert.worst_rate if ccert else None,
             "beta_common_heldout_fraction": ccert.fraction if ccert else None,
             "sampled_rate_ratio": cert.worst_rate / theirs
             if res.feasible and theirs > 0 else None,
             "sdp": {"lmis": res.n_lmis, "variables": res.n_variables,
                     "constraints": res.n_constraints, "bisection_steps": res.bisection_steps,
                     "solve_seconds": res.solve_seconds, "reduction": res.reduction}}
    block.update(_sweep_block(sweep))
    m_on, m_c = analysis.metrics_on, analysis.metrics_common
    if m_c is not None:
        block.update({
            "observed_rate_ratio": m_on["observed_rate"] / m_c["observed_rate"]
            if m_c["observed_rate"] and np.isfinite(m_c["observed_rate"]) else None,
            "iae_ratio": m_on["iae"] / m_c["iae"] if m_c["iae"] > 0 else None,
            "learned": m_on, "common": m_c})
    aff, acert = common.get("affine"), common.get("affine_certificate")
    if aff is not None:
        block["affine_in_state"] = {
            "beta": float(aff.beta), "kappa": aff.kappa,
            "heldout_worst": acert.worst_rate if acert else None,
            "heldout_fraction": acert.fraction if acert else None,
            "solve_seconds": aff.solve_seconds}
    return block


def _c_export_block(c_export) -> dict:
    b = c_export.get("benchmark")
    return {"max_abs_u_difference_on_run": c_export["max_abs_u_difference_on_run"],
            "c_step_us_median": b["c_step_us_median"] if b else None,
            "c_step_us_p99": b.get("c_step_us_p99") if b else None,
            "ctypes_step_us_median": b.get("ctypes_step_us_median") if b else None,
            "python_step_ms_median": b["python_step_ms_median"] if b else None,
            "speedup": b["speedup"] if b else None}


def _summary(scenario, analysis: RunAnalysis, cert, cert_true, robust, beta_certified,
             beta_run, training_log, network, loop, loop_off, true_ref, timings,
             verification) -> dict:
    summary = {
        "scenario": scenario.name, "beta": scenario.beta,
        "beta_certified": beta_certified, "beta_run": beta_run,
        "certified_fraction": cert.fraction, "heldout_points": cert.points,
        "heldout_excluded_successor_outside_box": cert.excluded,
        "worst_rate_heldout": cert.worst_rate, "worst_point": cert.worst_point,
        "beta_sampled_true_parameter": cert_true.worst_rate,
        "beta_relaxed": scenario.beta_relaxed,
        "beta_relaxed_certified": _verified(verification, "verified_beta_relaxed"),
        "beta_relaxed_grid_sampled": robust.beta_robust, "robust_points": robust.points,
        "robust_worst_point": robust.worst_point,
        "certificate": _certificate_block(verification),
        "training": _training_block(training_log, network),
        "closed_loop": _closed_loop_block(scenario, loop, loop_off, true_ref,
                                          analysis.metrics_on),
        "timing_ms": _timing_block(loop),
        "faults": loop.faults, "fault_steps": loop.fault_steps(),
        "plant_at_setpoint": analysis.plant,
        "stage_seconds": timings,
    }
    return summary


# ------------------------------------------------------------------ files
def _write_files(out: Path, scenario, loop, loop_off, loop_common, analysis: RunAnalysis,
                 beta_run, common) -> bool:
    """Per-step logs and figures; whether the rate heat map was drawn."""
    figures.write_log(out / "log_estimator_on.csv", scenario, loop)
    figures.write_log(out / "log_estimator_off.csv", scenario, loop_off)
    if loop_common is not None:
        figures.write_log(out / "log_common_metric.csv", scenario, loop_common)
    ref = analysis.x_true_ref
    figures.fig_states(out / "states.png", scenario, loop, loop_off, ref)
    figures.fig_input(out / "input.png", scenario, loop, loop_off)
    figures.fig_estimates(out / "estimates.png", scenario, loop)
    loops = [("estimator on", loop, "C0"), ("estimator off", loop_off, "C1--")]
    figures.fig_distance(out / "distance.png", scenario, loops, beta_run, scenario.beta_relaxed,
                         lemma=None if analysis.lemma is None
                         else ("estimator off", analysis.lemma))
    beta_common = float(common["result"].beta) if common else float("nan")
    has_heat = figures.fig_heatmap(out / "rate_heatmap.png", scenario, analysis.rate_map.R,
                                   analysis.rate_map.rates, beta_common)
    if loop_common is not None:
        figures.fig_comparison(out / "comparison.png", scenario, loop, loop_common, ref)
    if analysis.noise is not None:
        figures.fig_noise(out / "noise.png", scenario, loop, ref, analysis.noise)
    return has_heat


def write_report(out: Path, *, scenario, cert, cert_true, robust, beta_certified, beta_run,
                 training_log, network, loop, loop_off, loop_common, common, true_ref,
                 c_export, timings, command, batch, counts, robust_counts,
                 noise_study=None, verification=None) -> dict:
    """Write ``report.md``, the figures and ``summary.json`` into ``out``.

    Parameters
    ----------
    out : Path
        Output folder (exists).
    scenario : Scenario
        The scenario that was run.
    cert, cert_true : Certificate
        Held-out certificates over the box and at the true parameter.
    robust : RobustCertificate
        Robust rate of Proposition 1.
    beta_certified : float
        Verified rate over the continuous domain, rounded down (NaN without a
        verification).
    beta_run : float
        Rate the run uses for its envelopes (the design rate if verified).
    training_log : dict
        Rounds, seconds, points, settings and status of the training.
    network : MetricNetwork
        Architecture.
    loop, loop_off, loop_common : ClosedLoopResult
        Runs with the estimator on, off, and with the common metric (or None).
    common : dict or None
        Common metric result, its certificate and the ``β_SDP(r)`` sweep.
    true_ref : ReferenceResult
        Reference of the last setpoint with the true parameter.
    c_export : dict or None
        C export information and benchmark.
    timings : dict
        Wall time of each stage in seconds (``report_s`` is added).
    command : str
        Command line that produced the run.
    batch : callable
        Batch evaluator of the learned pair.
    counts, robust_counts : dict
        Held-out grid sizes of the certificate and of the robust check.
    noise_study : dict, optional
        Final estimates over further noise realisations, the Cramér–Rao bound
        of the run's data and the full-information estimate on them.
    verification : dict, optional
        Continuous certificates of the pair (``"pair"``) and of the common
        metrics (``"common"``, ``"affine"``) from
        :func:`ccm_casadi.continuous_certificate.certify_continuous`.

    Returns
    -------
    dict
        The summary.
    """
    t_rep = time.perf_counter()
    analysis = analyse_run(scenario, loop, loop_off, loop_common, batch, counts, true_ref,
                           _verified(verification, "verified_beta_relaxed"), noise_study)
    summary = _summary(scenario, analysis, cert, cert_true, robust, beta_certified, beta_run,
                       training_log, network, loop, loop_off, true_ref, timings, verification)
    if common is not None:
        summary["common_metric"] = _common_block(common, cert, analysis)
        bounds = _verified_ratio(summary.get("certificate"))
        summary["common_metric"]["verified_rate_ratio"] = None if bounds is None else bounds[0]
        summary["common_metric"]["verified_rate_ratio_upper"] = (None if bounds is None
                                                                 else bounds[1])
    if c_export is not None:
        summary["c_export"] = _c_export_block(c_export)
    if analysis.lemma_summary is not None:
        summary["lemma1_bound"] = analysis.lemma_summary
    has_heat = _write_files(out, scenario, loop, loop_off, loop_common, analysis, beta_run,
                            common)
    if analysis.noise is not None:
        summary["noise"] = analysis.noise
    timings["report_s"] = time.perf_counter() - t_rep
    summary.update(versions=versions(), seed=scenario.seed, command=command)
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=_json_default))
    ctx = ReportContext(
        scenario=scenario, summary=summary, cert=cert, cert_true=cert_true, robust=robust,
        training_log=training_log, network=network, counts=counts,
        robust_counts=robust_counts, loop=loop, analysis=analysis, common=common,
        has_heat=has_heat, has_common_loop=loop_common is not None, c_export=c_export,
        timings=timings)
    (out / "report.md").write_text(render(ctx))
    return summary
