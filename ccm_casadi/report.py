"""Report of a scenario run: ``report.md``, PNG figures and ``summary.json``.

Only this module (and the command line) writes files; the numerical modules
return plain data.
"""

from __future__ import annotations

import json
import platform
from pathlib import Path

import casadi as ca
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .certificate import box_grid, contraction_rates  # noqa: E402
from .reference import ReferenceGenerator  # noqa: E402

__all__ = ["loop_metrics", "lemma1_bound", "plant_at_setpoint", "write_report"]


def _versions() -> dict:
    import casadi
    import clarabel
    import cvxpy
    import matplotlib as mpl
    import scipy

    from . import __version__
    return {"python": platform.python_version(), "ccm_casadi": __version__,
            "casadi": casadi.__version__, "numpy": np.__version__, "scipy": scipy.__version__,
            "cvxpy": cvxpy.__version__, "clarabel": getattr(clarabel, "__version__", "?"),
            "matplotlib": mpl.__version__, "platform": platform.platform()}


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
    """Worst certified rate per parameter value over the held-out states and inputs."""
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


def _fig_states(path, scenario, loop, loop_off, x_true_ref):
    model = scenario.model
    t = np.arange(loop.x.shape[0]) * model.dt
    tk = t[:-1]
    P = scenario.paper_steps
    fig, axes = plt.subplots(model.n, 2, figsize=(11, 2.6 * model.n), squeeze=False)
    for col, (kmax, title) in enumerate([(P, f"the paper's window (first {P * model.dt:g} "
                                              f"{model.time_unit})"),
                                         (len(t) - 1, "the whole run")]):
        for i in range(model.n):
            ax = axes[i, col]
            ax.plot(t[:kmax + 1], loop.x[:kmax + 1, i], "C0", label="state, estimator on")
            ax.plot(t[:kmax + 1], loop_off.x[:kmax + 1, i], "C1--", label="state, estimator off")
            ax.step(tk[:kmax], loop.x_ref[:kmax, i], "C2", where="post", lw=1,
                    label="x* from r̂ (estimator on)")
            ax.step(t[:kmax + 1], x_true_ref[:kmax + 1, i], "k:", lw=1, where="post",
                    label="true setpoint equilibrium")
            ax.set_ylabel(model.state_names[i])
            if i == 0:
                ax.set_title(title)
            if i == model.n - 1:
                ax.set_xlabel(f"time [{model.time_unit}]")
    axes[0, 1].legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fig_input(path, scenario, loop, loop_off):
    model = scenario.model
    t = np.arange(loop.u.shape[0]) * model.dt
    fig, ax = plt.subplots(figsize=(8, 2.8))
    for j in range(model.m):
        ax.step(t, loop.u[:, j], where="post", label=f"{model.input_names[j]}, estimator on")
        ax.step(t, loop_off.u[:, j], "--", where="post", label="estimator off")
        ax.step(t, loop.u_ref[:, j], ":", where="post", lw=1, label="u* from r̂")
    sat = np.flatnonzero(loop.saturated)
    if sat.size:
        ax.plot(t[sat], loop.u[sat, 0], "rx", label="saturated")
    ax.set_xlabel(f"time [{model.time_unit}]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fig_estimates(path, scenario, loop):
    model = scenario.model
    t = np.arange(loop.estimate.shape[0]) * model.dt
    fig, axes = plt.subplots(1, model.l, figsize=(5 * model.l, 2.8), squeeze=False)
    for i in range(model.l):
        ax = axes[0, i]
        ax.step(t, loop.estimate[:, i], where="post", label="estimate r̂")
        ax.axhline(scenario.true_parameter[i], color="k", ls=":", label="true value")
        ax.axhspan(*model.parameter_box[i], color="0.9", zorder=-1)
        if scenario.estimator_start is not None:
            ax.axvline(scenario.estimator_start * model.dt, color="C3", lw=0.8,
                       label="estimator starts")
        ax.set_title(model.parameter_names[i])
        ax.set_xlabel(f"time [{model.time_unit}]")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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


def _fig_distance(path, scenario, loops, beta_run, beta_l, lemma=None):
    model = scenario.model
    fig, ax = plt.subplots(figsize=(8, 3.2))
    for label, loop, style in loops:
        t = np.arange(loop.distance.shape[0]) * model.dt
        ax.semilogy(t, np.maximum(loop.distance, 1e-16), style, label=label)
    loop = loops[0][1]
    d = loop.distance
    starts = sorted({sp.step for sp in scenario.setpoints} | (
        {scenario.estimator_start} if scenario.estimator_start else set()))
    for j, k0 in enumerate(starts):
        if k0 >= len(d) or d[k0] <= 0:
            continue
        ks = np.arange(k0, len(d))
        tt = ks * model.dt
        ax.semilogy(tt, d[k0] * (1 - beta_run) ** ((ks - k0) / 2), "k--", lw=0.8,
                    label=f"(1−β)^(k/2), β = {beta_run:.3f}" if j == 0 else None)
        ax.semilogy(tt, d[k0] * (1 - beta_l) ** ((ks - k0) / 2), "k:", lw=0.8,
                    label=f"(1−β_ℓ)^(k/2), β_ℓ = {beta_l:.3f}" if j == 0 else None)
    if lemma is not None:
        label, bound = lemma
        tt = np.arange(bound.shape[0]) * model.dt
        ax.semilogy(tt, bound, "C3-.", lw=1, label=f"Lemma 1 bound ({label})")
    ax.set_ylim(max(1e-12, np.nanmin(np.maximum(d, 1e-12)) / 10), None)
    ax.set_xlabel(f"time [{model.time_unit}]")
    ax.set_ylabel("Riemannian distance d_k")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fig_heatmap(path, scenario, Rg, rates, beta_common):
    model = scenario.model
    g = int(round(len(Rg) ** (1 / model.l)))
    if model.l != 2:
        return False
    a = np.unique(Rg[:, 0])
    b = np.unique(Rg[:, 1])
    Z = rates.reshape(len(a), len(b)).T
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    im = ax.pcolormesh(a, b, Z, shading="nearest", cmap="viridis")
    fig.colorbar(im, ax=ax, label="worst certified rate over held-out (x, u)")
    if np.isfinite(beta_common) and Z.min() < beta_common < Z.max():
        cs = ax.contour(a, b, Z, levels=[beta_common], colors="w")
        ax.clabel(cs, fmt={beta_common: f"β_common = {beta_common:.3f}"}, fontsize=7)
    elif np.isfinite(beta_common) and Z.min() >= beta_common:
        ax.text(0.02, 0.02, f"whole map above β_common = {beta_common:.3f} "
                f"(minimum {Z.min():.3f})", transform=ax.transAxes, color="w", fontsize=8)
    ax.plot(*scenario.true_parameter, "r*", ms=10, label="true parameter")
    ax.set_xlabel(model.parameter_names[0])
    ax.set_ylabel(model.parameter_names[1])
    ax.set_title(f"parameter-dependent metric ({g}×{g} grid); β_common = {beta_common:.3f}",
                 fontsize=8)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _fig_comparison(path, scenario, loop, loop_common, x_true_ref):
    model = scenario.model
    t = np.arange(loop.x.shape[0]) * model.dt
    fig, axes = plt.subplots(1, model.n + 1, figsize=(4.2 * (model.n + 1), 3))
    for i in range(model.n):
        ax = axes[i]
        ax.plot(t, loop.x[:, i], label="parameter-dependent metric")
        ax.plot(t, loop_common.x[:, i], "--", label="common metric")
        ax.step(t, x_true_ref[:, i], "k:", lw=1, where="post", label="true setpoint equilibrium")
        ax.set_title(model.state_names[i], fontsize=9)
        ax.set_xlabel(f"time [{model.time_unit}]")
    axes[0].legend(fontsize=7)
    ax = axes[-1]
    ax.semilogy(t[:-1], np.maximum(loop.distance, 1e-16), label="learned M(x, r̂)")
    ax.semilogy(t[:-1], np.maximum(loop_common.distance, 1e-16), "--", label="common M")
    ax.set_title("metric distance d_k", fontsize=9)
    ax.set_xlabel(f"time [{model.time_unit}]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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


def _fig_noise(path, scenario, loop, x_true_ref, block):
    model = scenario.model
    t = np.arange(loop.x.shape[0]) * model.dt
    spread = "realisations" in block and model.l == 2
    fig, axes = plt.subplots(1, 3 if spread else 2, figsize=(15 if spread else 11, 3.4))
    err = np.linalg.norm(loop.x - x_true_ref, axis=1)
    axes[0].semilogy(t, np.maximum(err, 1e-12), label="‖x − x*_true‖ (true state)")
    axes[0].semilogy(t, np.maximum(np.linalg.norm(loop.y - x_true_ref, axis=1), 1e-12), ".",
                     ms=2, label="‖y − x*_true‖ (measured)")
    t0 = block["bound_window_start_step"] * model.dt
    axes[0].hlines(block["tracking_bound"], t0, t[-1], colors="k", linestyles="--",
                   label=f"bound {block['tracking_bound']:.2e}")
    axes[0].set_xlabel(f"time [{model.time_unit}]")
    axes[0].legend(fontsize=7)
    r = np.asarray(scenario.true_parameter, float)
    tk = t[:-1]
    for i in range(model.l):
        axes[1].plot(tk, 100 * (loop.estimate[:, i] - r[i]) / r[i], label=model.parameter_names[i])
    axes[1].axhspan(-2, 2, color="0.9", zorder=-1, label="±2 %")
    axes[1].set_ylim(-10, 10)  # the first steps' larger errors are in estimates.png
    axes[1].set_ylabel("estimate error [%] (axis clipped at ±10)")
    axes[1].set_xlabel(f"time [{model.time_unit}]")
    axes[1].legend(fontsize=7)
    if spread:
        ax = axes[2]
        finals = 100 * (np.asarray(block["realisations"]["final_estimates"]) - r) / r
        ax.plot(finals[:, 0], finals[:, 1], "o", ms=4, mfc="none",
                label=f"{len(finals)} further noise seeds")
        this = 100 * (loop.estimate[-1] - r) / r
        ax.plot(this[0], this[1], "r*", ms=9, label=f"this run (seed {scenario.noise_seed})")
        cov = np.asarray(block["cramer_rao"]["covariance"]) * 1e4 / np.outer(r, r)
        vals, vecs = np.linalg.eigh(cov)
        phi = np.linspace(0, 2 * np.pi, 200)
        circle = np.stack([np.cos(phi), np.sin(phi)])
        for k, style in ((1, "k-"), (2, "k--")):
            e = vecs @ (k * np.sqrt(np.maximum(vals, 0))[:, None] * circle)
            ax.plot(e[0], e[1], style, lw=0.8, label=f"Cramér–Rao {k}σ")
        ax.add_patch(plt.Rectangle((-2, -2), 4, 4, color="0.9", zorder=-1, label="±2 %"))
        ax.set_xlabel(f"final error of {model.parameter_names[0]} [%]")
        ax.set_ylabel(f"final error of {model.parameter_names[1]} [%]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _write_log(path, scenario, loop):
    """Per-step log of a run as CSV: x, y, x*, u*, u, r̂, d_k, d_(k+1)/d_k and the flags."""
    model = scenario.model
    K = loop.u.shape[0]
    cols = (["step", "time"] + [f"x{i + 1}" for i in range(model.n)]
            + [f"y{i + 1}" for i in range(model.n)] + [f"x_ref{i + 1}" for i in range(model.n)]
            + [f"u_ref{j + 1}" for j in range(model.m)] + [f"u{j + 1}" for j in range(model.m)]
            + [f"r_hat{i + 1}" for i in range(model.l)] + ["distance", "ratio"]
            + ["saturated", "geodesic_fallback", "estimator_failed", "reference_failed",
               "measurement_invalid"])
    ratio = np.append(loop.ratio, np.nan)
    rows = np.column_stack([
        np.arange(K), np.arange(K) * model.dt, loop.x[:K], loop.y[:K], loop.x_ref, loop.u_ref,
        loop.u, loop.estimate, loop.distance, ratio,
        *[getattr(loop, f).astype(int) for f in ("saturated", "geodesic_fallback",
                                                 "estimator_failed", "reference_failed",
                                                 "measurement_invalid")]])
    np.savetxt(path, rows, delimiter=",", header=",".join(cols), comments="", fmt="%.12g")


def _fmt(v, spec=".4f"):
    if v is None:
        return "—"
    if isinstance(v, float) and not np.isfinite(v):
        return "—"
    return format(v, spec)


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
        Rounds, seconds, points and status of the training.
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
        Wall time of each stage in seconds.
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
    import time as _time
    model = scenario.model
    t_rep = _time.perf_counter()
    x_true_ref = _true_references(scenario)
    m_on = loop_metrics(scenario, loop, x_true_ref)
    m_off = loop_metrics(scenario, loop_off, x_true_ref)
    r_true = np.asarray(scenario.true_parameter, float)
    rel = np.abs(loop.estimate - r_true) / np.abs(r_true)
    within = np.flatnonzero(np.max(rel, axis=1) <= 0.01)
    final_err = float(np.linalg.norm(loop.x[-1] - true_ref.x_ref))
    Rg, rate_map = _rate_map(batch, model, {"x": max(9, counts["x"] // 2), "u": counts["u"]})
    tm = loop.timing_ms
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
        "training": {"points": training_log["points"], "parameters": network.n_weights,
                     "rounds": len(training_log["rounds"]), "seconds": training_log["seconds"],
                     "solver_status": training_log["solver_status"],
                     "converged": training_log["converged"],
                     "reused": training_log.get("reused", False)},
        "closed_loop": {
            "final_state": loop.x[-1].tolist(), "final_error_to_true_setpoint": final_err,
            "final_estimate": loop.estimate[-1].tolist(), "true_parameter": r_true.tolist(),
            "estimate_relative_error": float(np.max(rel[-1])),
            "first_step_estimate_within_1pct": int(within[0]) if within.size else None,
            "estimator_off_final_error": float(np.linalg.norm(loop_off.x[-1] - true_ref.x_ref)),
            "iae": m_on["iae"], "settling_time": m_on["settling_time"],
            "observed_ratio": m_on["observed_ratio"]},
        "timing_ms": {"geodesic_median": float(np.nanmedian(tm["geodesic"])),
                      "mhe_median": float(np.nanmedian(tm["mhe"])) if np.any(
                          np.isfinite(tm["mhe"])) else None,
                      "reference_median": float(np.nanmedian(tm["reference"])),
                      "control_step_median": float(np.nanmedian(tm["control_step"]))},
        "faults": loop.faults, "fault_steps": loop.fault_steps(),
        "plant_at_setpoint": plant_at_setpoint(scenario, true_ref),
        "stage_seconds": timings,
    }
    if common is not None:
        res, sweep, ccert = common["result"], common["sweep"], common["certificate"]
        block = {"beta_common": float(res.beta),
                 "beta_sdp_range": [float(v) for v in sweep.beta_range],
                 "beta_common_heldout_worst": ccert.worst_rate if ccert else None,
                 "beta_common_heldout_fraction": ccert.fraction if ccert else None,
                 "certified_rate_ratio": cert_true.worst_rate / float(res.beta)
                 if res.feasible else None,
                 "sdp": {"lmis": res.n_lmis, "variables": res.n_variables,
                         "constraints": res.n_constraints,
                         "bisection_steps": res.bisection_steps,
                         "solve_seconds": res.solve_seconds, "reduction": res.reduction}}
        if loop_common is not None:
            m_c = loop_metrics(scenario, loop_common, x_true_ref)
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
        summary["common_metric"] = block
    if c_export is not None:
        b = c_export.get("benchmark")
        summary["c_export"] = {
            "max_abs_u_difference_on_run": c_export["max_abs_u_difference_on_run"],
            "c_step_us_median": b["c_step_us_median"] if b else None,
            "c_step_us_p99": b.get("c_step_us_p99") if b else None,
            "ctypes_step_us_median": b.get("ctypes_step_us_median") if b else None,
            "python_step_ms_median": b["python_step_ms_median"] if b else None,
            "speedup": b["speedup"] if b else None}
    # ---- per-step logs ----
    _write_log(out / "log_estimator_on.csv", scenario, loop)
    _write_log(out / "log_estimator_off.csv", scenario, loop_off)
    if loop_common is not None:
        _write_log(out / "log_common_metric.csv", scenario, loop_common)
    # ---- figures ----
    _fig_states(out / "states.png", scenario, loop, loop_off, x_true_ref)
    _fig_input(out / "input.png", scenario, loop, loop_off)
    _fig_estimates(out / "estimates.png", scenario, loop)
    loops = [("estimator on", loop, "C0"), ("estimator off", loop_off, "C1--")]
    lemma, lb = None, None
    beta_l = summary["beta_relaxed_certified"]
    if np.isfinite(beta_l) and beta_l > 0 and np.all(loop_off.estimate == loop_off.estimate[0]):
        lemma = lemma1_bound(scenario, loop_off, batch, beta_l)
        lb = {"run": "estimator off", "beta_robust": beta_l, "beta_robust_is": "verified",
              "final": float(lemma[-1]), "final_distance": float(loop_off.distance[-1]),
              "held": bool(np.all(loop_off.distance <= lemma * (1 + 1e-9) + 1e-12))}
        summary["lemma1_bound"] = lb
    _fig_distance(out / "distance.png", scenario, loops, beta_run, scenario.beta_relaxed,
                  lemma=None if lemma is None else ("estimator off", lemma))
    beta_common = float(common["result"].beta) if common else float("nan")
    has_heat = _fig_heatmap(out / "rate_heatmap.png", scenario, Rg, rate_map, beta_common)
    if loop_common is not None:
        _fig_comparison(out / "comparison.png", scenario, loop, loop_common, x_true_ref)
    if np.any(np.asarray(scenario.noise_std) > 0):
        summary["noise"] = _noise_block(scenario, loop, x_true_ref, noise_study)
        _fig_noise(out / "noise.png", scenario, loop, x_true_ref, summary["noise"])
    timings["report_s"] = _time.perf_counter() - t_rep
    summary["versions"] = _versions()
    summary["seed"] = scenario.seed
    summary["command"] = command
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=_json_default))
    (out / "report.md").write_text(_markdown(
        scenario, summary, cert, cert_true, robust, training_log, network, counts,
        robust_counts, loop, m_on, m_off, common, has_heat, loop_common is not None, c_export,
        timings, Rg, rate_map))
    return summary


def _point_text(p: dict) -> str:
    return ", ".join(f"{k} = {np.round(np.asarray(v, float), 4).tolist()}" for k, v in p.items())


def _verdict(verified: float, worst: float, target: float, what: str) -> str:
    """One sentence: is ``target`` proved, refuted at a point, or open?"""
    if verified >= target:
        return f"{what} = {target} is **proved** over the whole continuous domain."
    if worst < target:
        return (f"{what} = {target} does **not** hold: a domain point has rate {worst:.4f}; "
                f"the largest rate proved is {verified:.4f}.")
    return (f"{what} = {target} is neither proved nor refuted within the budget: proved "
            f"{verified:.4f}, worst point found {worst:.4f}.")


def _certificate_section(scenario, s) -> list:
    """Markdown of the verified certificate (or a plain statement that there is none)."""
    c = s.get("certificate")
    lines = ["### Verified certificate over the continuous domain\n"]
    if c is None:
        lines.append("This run did not verify (`--no-verify`): there is **no certified rate**; "
                     "every rate below is a value at sampled points.\n")
        return lines
    lines.append(
        "Branch and bound over boxes of `(x, u, r)` with `x+ ∈ X` (nominal) and of "
        "`(x, u, r, r̂)` (robust, Proposition 1), each box bounded rigorously by affine "
        "arithmetic through the plant's and the network's CasADi graphs with outward rounding "
        f"(`ccm_casadi/verify.py` says why each step is sound), on {c.get('workers')} Dask "
        "workers. The worst point is the lowest rate at a concrete domain point, from the box "
        "centres and a multi-start IPOPT falsifier: a *sampled* upper bound of the minimum."
        + (" These figures (and their seconds) were computed by an earlier run with the same "
           "metric, plant and budgets and reused from its `verification.json`."
           if c.get("reused") else "") + "\n")
    lines.append("| domain | verified β (sound lower bound) | worst point found (sampled) | "
                 "gap | boxes | boxes/s | seconds | stopped |")
    lines.append("|---|---|---|---|---|---|---|---|")
    for name, label in (("nominal", "nominal (r̂ = r)"), ("robust", "robust (r̂ ≠ r)")):
        d = c.get(name)
        if d is None:
            continue
        point = c.get("falsified_point" if name == "nominal" else "falsified_point_relaxed", {})
        lines.append(f"| {label} | **{d['verified_beta']:.4f}** | {d['falsified_worst']:.4f} at "
                     f"{_point_text(point)} | {d['gap']:.4f} | {d['boxes']} | "
                     f"{_fmt(d.get('boxes_per_second'), '.0f')} | {d['seconds']:.0f} | "
                     f"{d['stopped']} |")
    lines.append("")
    lines.append(_verdict(c["verified_beta"], c["falsified_worst"], scenario.beta,
                          "The designed rate β"))
    if "verified_beta_relaxed" in c:
        lines.append(" " + _verdict(c["verified_beta_relaxed"], c["falsified_worst_relaxed"],
                                    scenario.beta_relaxed, "The robust rate β_ℓ"))
    if not c.get("consistent", True):
        lines.append(" **A falsified point lies below a verified bound: the verifier is wrong "
                     "somewhere; do not trust these figures.**")
    for name, label in (("common_metric", "constant common metric"),
                        ("affine_metric", "common metric affine in the state")):
        cm = c.get(name)
        if cm is not None:
            lines.append(f"\n\nThe {label}, verified by the same verifier: proved "
                         f"{cm['verified_beta']:.4f}, worst point found "
                         f"{cm['falsified_worst']:.4f} ({cm['boxes']} boxes).")
            if cm["verified_beta"] > c["verified_beta"]:
                lines.append(f" Its proved rate is **higher** than the learned pair's "
                             f"({c['verified_beta']:.4f}).")
            elif c["verified_beta"] > cm["falsified_worst"]:
                lines.append(" The learned pair's proved rate is above this metric's worst "
                             "point: the pair provably beats it.")
    lines.append("\n")
    return lines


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


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def _markdown(scenario, s, cert, cert_true, robust, tlog, network, counts, robust_counts, loop,
              m_on, m_off, common, has_heat, has_common_loop, c_export, timings, Rg,
              rate_map) -> str:
    model = scenario.model
    cl = s["closed_loop"]
    L = []
    add = L.append
    add(f"# Scenario `{scenario.name}` — adaptive contraction-based control of `{model.name}`\n")
    add(f"Produced by `{s['command']}` (seed {scenario.seed}) with ccm_casadi "
        f"{s['versions']['ccm_casadi']}, Python {s['versions']['python']}, CasADi "
        f"{s['versions']['casadi']}, NumPy {s['versions']['numpy']}, CVXPY "
        f"{s['versions']['cvxpy']}, Clarabel {s['versions']['clarabel']} on "
        f"{s['versions']['platform']}. Every number and figure below comes from that run; "
        "`summary.json` holds them in machine-readable form.\n")
    add("## Wall time of each stage\n")
    add("| stage | seconds |\n|---|---|")
    for k, v in timings.items():
        add(f"| {k.removesuffix('_s').replace('_', ' ')} | {v:.1f} |")
    add("")
    add("## Offline: training and certificate\n")
    reused = " (reused from the saved pair of a previous run with the same key)" if tlog.get(
        "reused") else ""
    st = tlog["settings"]
    add(f"Network: inputs normalised `(x, r)`, hidden layers {network.hidden_layers} (tanh), "
        f"{network.n_weights} weights, `M = {network.m_floor} I + L Lᵀ`. Trained with IPOPT "
        f"(Gauss–Newton Hessian, proximal outer loop) on the hinge `max(0, ε − λ_min(Ω))`, "
        f"ε = {st['epsilon']}, at β + {st['beta_margin']} on nominal points and at β_ℓ + "
        f"{st['beta_margin']} on cross-parameter points; initial grid {st['x_count']}^{model.n} "
        f"states × {st['u_count']}^{model.m} inputs × {st['r_count']}^{model.l} parameters"
        f"{reused}. Transitions whose successor leaves the state box are outside the problem "
        f"(the plant is operated inside its state constraints): {tlog['dropped']} of the "
        "initial grid points were dropped for that.\n")
    add("| round | points | IPOPT iterations | loss | training points satisfied | "
        "check violations | worst check margin | added | seconds | status |")
    add("|---|---|---|---|---|---|---|---|---|---|")
    for r in tlog["rounds"]:
        add(f"| {r['round']} | {r['points']} | {r['iterations']} | {r['loss']:.2e} | "
            f"{100 * r['fraction_satisfied']:.2f}% | {r['violations']}/{r['check_points']} | "
            f"{r['worst_check_rate']:+.4f} | {r['added']} | {r['seconds']:.1f} | {r['status']} |")
    add(f"\nTotal training time {tlog['seconds']:.1f} s; the refinement "
        f"{'ended with a clean check' if tlog['converged'] else 'ran out of its round budget'}.\n")
    L.extend(_certificate_section(scenario, s))
    add(f"**Sampled check** on a held-out grid never used in training: {counts['x']}^{model.n} "
        f"states × {counts['u']}^{model.m} inputs × {counts['r']}^{model.l} parameters "
        f"(over 3× denser than training in every direction), {cert.points} transitions checked "
        f"({cert.excluded} left out because the successor leaves the state box). The condition "
        "is `λ_max(Φᵀ M(x+) Φ − (1−β) M(x)) < 0` with `Φ = A + B K`. These are rates at "
        "grid points (sampled), not a certificate: the verified figures are above.\n")
    add("| quantity | value |\n|---|---|")
    add(f"| designed β | {scenario.beta} |")
    add(f"| held-out points holding at β | {cert.held}/{cert.points} "
        f"({100 * cert.fraction:.3f}%) |")
    add(f"| worst rate over the held-out grid (sampled) | {cert.worst_rate:.4f} at x = "
        f"{np.round(cert.worst_point['x'], 3).tolist()}, u = "
        f"{np.round(cert.worst_point['u'], 3).tolist()}, r = "
        f"{np.round(cert.worst_point['r'], 3).tolist()} |")
    add(f"| worst rate at the true parameter (sampled) | {cert_true.worst_rate:.4f} |")
    add(f"| rate used by the run (envelopes; the verified β, capped at the design) | "
        f"{s['beta_run']:.4f} |")
    add(f"| robust rate β_ℓ (Proposition 1, sampled), {robust_counts['r']}^{model.l} × "
        f"{robust_counts['r']}^{model.l} (r̂, r) pairs, {robust.points} points | "
        f"{robust.beta_robust:.4f} (paper: {scenario.beta_relaxed}) |")
    add("")
    if cert.fraction < 1:
        fails = cert.failures[:8]
        add(f"The designed β = {scenario.beta} does **not** hold everywhere: "
            f"{cert.points - cert.held} held-out points fail. The worst (x, u, r):\n")
        add("```")
        for row in fails:
            add("  ".join(f"{v:8.4f}" for v in row))
        add("```")
        names = model.state_names + model.input_names + model.parameter_names
        fails_all = cert.failures
        add("The failing points (up to 50 worst) span: " + "; ".join(
            f"{nm.split(' ')[0]} ∈ [{fails_all[:, i].min():.3f}, {fails_all[:, i].max():.3f}]"
            for i, nm in enumerate(names)) + ".\n")
    if robust.beta_robust < scenario.beta_relaxed:
        add(f"The sampled robust rate {robust.beta_robust:.4f} falls short of the paper's β_ℓ = "
            f"{scenario.beta_relaxed}; worst pair r̂ = "
            f"{np.round(robust.worst_point['r_hat'], 3).tolist()}, r = "
            f"{np.round(robust.worst_point['r'], 3).tolist()}, x = "
            f"{np.round(robust.worst_point['x'], 3).tolist()}.\n")
    if has_heat:
        add("![worst certified rate per parameter](rate_heatmap.png)\n")
        add(f"Worst certified rate over held-out states and inputs for each parameter value "
            f"(range {rate_map.min():.4f} – {rate_map.max():.4f}).\n")
    if common is not None:
        res, sweep, ccert = common["result"], common["sweep"], common["certificate"]
        cm = s["common_metric"]
        add("## Baseline: one common metric for the whole box (CVXPY + Clarabel)\n")
        add(f"{res.message}\n")
        add("| quantity | value |\n|---|---|")
        add(f"| β_common (constant W = M⁻¹, constant Y = K W, bisection) | {res.beta:.4f} |")
        if ccert is not None:
            add(f"| β_common re-checked on the same held-out grid | {ccert.held}/{ccert.points} "
                f"hold, worst rate {ccert.worst_rate:.4f} |")
        lo, hi = sweep.beta_range
        add(f"| β_SDP(r), best constant metric at one parameter value, over "
            f"{len(sweep.beta)} values incl. the corners and the true parameter | "
            f"[{lo:.4f}, {hi:.4f}] |")
        i_true = int(np.argmin(np.linalg.norm(sweep.R - scenario.true_parameter, axis=1)))
        add(f"| β_SDP at the true parameter | {sweep.beta[i_true]:.4f} |")
        add(f"| learned pair: certified β at the true parameter / over the whole box | "
            f"{cert_true.worst_rate:.4f} / {cert.worst_rate:.4f} |")
        add(f"| **certified rate ratio** (learned, sampled at the true parameter / β_common) | "
            f"{_fmt(cm['certified_rate_ratio'], '.3f')} |")
        aff, acert = common.get("affine"), common.get("affine_certificate")
        if aff is not None and aff.feasible and acert is not None:
            add(f"| common W(x), Y(x) affine in the state (κ = {aff.kappa:g}): SDP β / held-out "
                f"worst rate / held-out fraction at its β | {aff.beta:.4f} / "
                f"{acert.worst_rate:.4f} / {100 * acert.fraction:.3f}% |")
        add(f"| SDP size | {res.n_lmis} LMIs, {res.n_variables} variables, "
            f"{res.n_constraints} constraint rows; {res.bisection_steps} bisection solves in "
            f"{res.solve_seconds:.1f} s; sweep {sweep.solve_seconds:.1f} s |")
        add("")
        if has_common_loop:
            lm, cmm = cm["learned"], cm["common"]
            add("The paper's scenario run with both controllers (same estimator, same reference "
                "generator; the common pair's geodesic is the straight line):\n")
            add("![learned vs common metric](comparison.png)\n")
            add("| | parameter-dependent metric | common metric | ratio |\n|---|---|---|---|")
            add(f"| observed per-step ratio d_(k+1)/d_k after the last setpoint change "
                f"(median) | {_fmt(lm['observed_ratio'])} | {_fmt(cmm['observed_ratio'])} | |")
            add(f"| observed rate 1 − ratio² | {_fmt(lm['observed_rate'])} | "
                f"{_fmt(cmm['observed_rate'])} | **{_fmt(cm['observed_rate_ratio'], '.3f')}** |")
            add(f"| settling time to 1 % of the setpoint change [{model.time_unit}] | "
                f"{_fmt(lm['settling_time'], '.1f')} | {_fmt(cmm['settling_time'], '.1f')} | |")
            add(f"| integral of absolute error | {lm['iae']:.4f} | {cmm['iae']:.4f} | "
                f"{_fmt(cm['iae_ratio'], '.3f')} |")
            add("")
            orr, irr = cm.get("observed_rate_ratio"), cm.get("iae_ratio")
            if orr is not None and orr < 1.1:
                add(f"**Plainly:** on this scenario the common metric's closed loop converges "
                    f"about as fast as the parameter-dependent one's (observed rate ratio "
                    f"{orr:.3f}). The parameter-dependent metric's advantage here is in what is "
                    f"certified (certified rate ratio {_fmt(cm['certified_rate_ratio'], '.3f')}),"
                    " not in the observed convergence.\n")
            if irr is not None and irr > 1:
                add(f"The learned controller's integral of absolute error is "
                    f"{irr:.2f}× the common one's: its gain drives the states harder in the "
                    "transients (see the comparison figure), which a larger certified rate "
                    "does not forbid: a contraction rate bounds the decay of the metric "
                    "distance, not the size of the excursion in each state.\n")
            if aff is not None and acert is not None and acert.worst_rate > cert.worst_rate:
                add(f"A common metric that depends on the *state* (affine W(x)) certifies "
                    f"{acert.worst_rate:.4f} over the whole box on the held-out grid, more than "
                    f"the learned pair's worst case {cert.worst_rate:.4f}: on this plant the "
                    "state dependence, not the parameter dependence, buys most of the rate.\n")
            ps = s["plant_at_setpoint"]
            if ps["controllability"] < 0.05:
                add(f"At the last setpoint the plant's slowest open-loop pole is "
                    f"{ps['slowest']:.3f} per step and the plant is nearly uncontrollable "
                    f"there (smallest/largest singular value of [B, AB, …] = "
                    f"{ps['controllability']:.2g}), so both closed loops settle at a pace the "
                    "plant sets; the observed ratio answers how fast the loops actually "
                    "converge, the certified ratio what each certificate guarantees over its "
                    "box.\n")
    add("## Online: the closed loop\n")
    add(f"Plant with the true parameter r = {np.round(scenario.true_parameter, 4).tolist()}, "
        f"initial estimate {np.round(scenario.initial_estimate, 4).tolist()}, estimator from "
        f"step {scenario.estimator_start} (horizon {scenario.horizon}), setpoints "
        + ", ".join(f"{list(sp.x)} from step {sp.step}" for sp in scenario.setpoints)
        + f", {scenario.steps} steps of {model.dt} {model.time_unit}.\n")
    ps = s["plant_at_setpoint"]
    add(f"The left column of the figures shows the first {scenario.paper_steps} steps "
        f"({scenario.paper_steps * model.dt:g} {model.time_unit}, the paper's window), the "
        f"right the whole run. At the last setpoint the linearised plant's eigenvalues are "
        + ", ".join(f"{complex(a, b):.3f}".replace("+0.000j", "").replace("(", "").replace(
            ")", "") for a, b in ps["eigenvalues"])
        + f" (slowest modulus {ps['slowest']:.3f} per step); smallest/largest singular value "
        f"of the controllability matrix [B, AB, …]: {ps['controllability']:.2g}"
        + (" — nearly uncontrollable there, so part of the state settles at the plant's own "
           "pace whatever the controller does" if ps["controllability"] < 0.05 else "")
        + ".\n")
    for note in scenario.report_notes:
        add(f"{note}\n")
    add("Per-step logs (x, measured y, x*, u*, u, r̂, d_k, d_(k+1)/d_k and the fault flags): "
        "`log_estimator_on.csv`, `log_estimator_off.csv`"
        + (", `log_common_metric.csv`" if has_common_loop else "") + ".\n")
    add("![states](states.png)\n")
    add("![input](input.png)\n")
    add("![estimates](estimates.png)\n")
    add("![Riemannian distance](distance.png)\n")
    if "noise" in s:
        nb = s["noise"]
        add(f"**Measurement noise**: the estimator and the controller see the state plus "
            f"Gaussian noise of standard deviation {nb['measurement_std']} (seed "
            f"{nb['noise_seed']}); the truth is logged apart. From step "
            f"{nb['bound_window_start_step']} on, the true state stays within "
            f"**{nb['tracking_bound']:.2e}** (Euclidean) of the true setpoint equilibrium, and "
            f"the estimate within {100 * nb['estimate_relative_error_max_in_window']:.2f} % of "
            f"the true parameter ({100 * nb['estimate_relative_error_final']:.2f} % at the "
            "end" + ("" if nb["estimate_within_2pct_from_step"] is None else
                     f"; within 2 % from step {nb['estimate_within_2pct_from_step']} on")
            + ").\n")
        add("![noise](noise.png)\n")
        rb, cr, fi = nb.get("realisations"), nb.get("cramer_rao"), nb.get("full_information")
        if rb:
            names = scenario.model.parameter_names
            add(f"How much of that is this noise realisation: the same loop with "
                f"{len(rb['seeds'])} further noise seeds ({rb['seeds'][0]}–{rb['seeds'][-1]}), "
                "and the Cramér–Rao bound of this run's data (unknowns x₀ and r, inputs as "
                "applied, at the truth; no unbiased estimator from these measurements can do "
                "better):\n")
            add("| quantity | " + " | ".join(names) + " |")
            add("|---|" + "---|" * len(names))
            add("| Cramér–Rao standard deviation | " + " | ".join(
                f"{100 * v:.2f} %" for v in cr["std_relative"]) + " |")
            add(f"| RMS final error over the {len(rb['seeds'])} seeds | " + " | ".join(
                f"{100 * v:.2f} %" for v in rb["rms_relative_error_per_parameter"]) + " |")
            add("| this run's final error | " + " | ".join(
                f"{100 * v:.2f} % ({e:.2f} σ)" for v, e in zip(
                    nb["estimate_relative_error_final_per_parameter"], cr["run_error_in_std"],
                    strict=True)) + " |")
            add("")
            add(f"Largest final relative error of the two within 1 % / 2 % / 5 % in "
                f"{100 * rb['within']['1%']:.0f} % / {100 * rb['within']['2%']:.0f} % / "
                f"{100 * rb['within']['5%']:.0f} % of the seeds (median "
                f"{100 * rb['median_final_relative_error']:.2f} %); estimator fallbacks over "
                f"all seeds: {rb['estimator_failures']}."
                + ("" if not fi else
                   f" The full-information estimate (one output-error fit over the whole run, "
                   f"no window) on this run's data is {np.round(fi['estimate'], 6).tolist()}, "
                   f"{100 * fi['relative_difference_to_run']:.2f} % from the estimator's "
                   "final estimate" + ("" if fi["success"] else " (IPOPT did not converge)")
                   + "."))
            add("")
    lb = s.get("lemma1_bound")
    if lb:
        add("The distance figure also shows, for the run with the estimator off (a fixed, "
            "wrong estimate), a bound in the manner of the paper's Lemma 1. The lemma's own "
            "form, with ‖g‖‖u* − û*‖, presumes matched uncertainty (an input that makes the same "
            "reference state feasible for the true plant); "
            + (f"here the parameter moves the successor in directions no input reaches "
               f"({100 * s['plant_at_setpoint']['unmatched']:.0f} % of ∂x+/∂r is outside the "
               "range of B at the last setpoint), so no such input exists and "
               if s["plant_at_setpoint"]["unmatched"] > 1e-6 else "where that fails, ")
            + "the general form is evaluated instead: the reference's model mismatch "
            f"w_k = x*_(k+1) − f(r, x*_k) − g(r, x*_k) û*_k, the robust rate β_ℓ = "
            f"{lb['beta_robust']:.4f} and α₂ from M over a state grid. It ends at "
            f"{lb['final']:.2e} against a distance of {lb['final_distance']:.2e} and it "
            f"{'holds' if lb['held'] else 'does NOT hold'} at every step"
            + (" (measurement noise is not part of the bound)" if "noise" in s else "")
            + ".\n")
    add("| quantity | estimator on | estimator off |\n|---|---|---|")
    add(f"| final state | {np.round(loop.x[-1], 6).tolist()} | — |")
    add(f"| final error to the true setpoint equilibrium | {cl['final_error_to_true_setpoint']:.2e}"
        f" | {cl['estimator_off_final_error']:.2e} |")
    add(f"| final estimate | {np.round(cl['final_estimate'], 6).tolist()} | "
        f"{np.round(scenario.initial_estimate, 4).tolist()} (held) |")
    add(f"| largest relative estimate error at the end | {cl['estimate_relative_error']:.2e} | |")
    add(f"| first step with the estimate within 1 % | "
        f"{cl['first_step_estimate_within_1pct']} | |")
    add(f"| integral of absolute error | {m_on['iae']:.4f} | {m_off['iae']:.4f} |")
    add(f"| settling time to 1 % of the last setpoint change [{model.time_unit}] | "
        f"{_fmt(m_on['settling_time'], '.1f')} | {_fmt(m_off['settling_time'], '.1f')} |")
    add("")
    tm = s["timing_ms"]
    add(f"Median time per step: geodesic + control {tm['geodesic_median']:.2f} ms, MHE "
        f"{_fmt(tm['mhe_median'], '.2f')} ms, reference {tm['reference_median']:.2f} ms, "
        f"whole control step {tm['control_step_median']:.2f} ms.\n")
    f = s["faults"]
    add(f"Fallbacks: geodesic {f['geodesic_fallback']}, estimator {f['estimator_failed']}, "
        f"reference {f['reference_failed']}, invalid measurement {f['measurement_invalid']}; "
        f"input saturated at {f['saturated']} steps.")
    for name, steps in s["fault_steps"].items():
        if steps:
            add(f"- {name.replace('_', ' ')} at steps {steps}")
    add("")
    if c_export is not None:
        add("## Exported C controller\n")
        add(f"`c/` holds {', '.join(c_export['files'])}: plain C99, libm only, entry point "
            "`ccm_control`. Over the run above the C controller reproduces the Python "
            f"controller's input to {c_export['max_abs_u_difference_on_run']:.1e}.\n")
        b = c_export.get("benchmark")
        if b:
            add("| controller | median per step | p99 |\n|---|---|---|")
            add(f"| C, tight C loop | {b['c_step_us_median']:.1f} µs | "
                f"{b.get('c_step_us_p99', float('nan')):.1f} µs |")
            add(f"| C through ctypes | {b['ctypes_step_us_median']:.1f} µs | |")
            add(f"| Python/CasADi (IPOPT geodesic) | {b['python_step_ms_median']:.2f} ms | "
                f"{b.get('python_step_ms_p99', float('nan')):.2f} ms |")
            add(f"\nSpeed-up of the C loop over the Python controller, measured in the same "
                f"run on the same random points of the boxes: **{b['speedup']:.0f}×**.\n")
        elif c_export.get("benchmark_error"):
            add(f"The benchmark failed: {c_export['benchmark_error']}\n")
    return "\n".join(L) + "\n"
