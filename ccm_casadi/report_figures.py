"""Figures and per-step logs of a report (the files beside ``report.md``).

Each function draws one PNG (or writes one CSV) from the run's results; none
computes a figure of merit (that is :mod:`ccm_casadi.report`'s analysis).
"""

from __future__ import annotations

import inspect

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["fig_states", "fig_input", "fig_estimates", "fig_distance", "fig_heatmap",
           "fig_comparison", "fig_noise", "write_log"]


#: Parameter entries the figure functions share (filled in by :func:`_shared_doc`).
_PARAMETERS = {
    "path": "path : Path\n    PNG file to write.",
    "scenario": "scenario : Scenario\n    The scenario that was run.",
    "loop": "loop : ClosedLoopResult\n    The run with the estimator on.",
    "loop_off": "loop_off : ClosedLoopResult\n    The run with the estimator off.",
    "x_true_ref": "x_true_ref : ndarray, shape (K + 1, n)\n    Reference of the setpoint in "
                  "force at each step, with the true parameter.",
}


def _shared_doc(func):
    """Fill the ``{name}`` entries of ``func``'s docstring from :data:`_PARAMETERS`."""
    func.__doc__ = inspect.cleandoc(func.__doc__).format(**_PARAMETERS)
    return func


def _save(fig, path):
    """Lay out ``fig``, write it to ``path`` as PNG and close it."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@_shared_doc
def fig_states(path, scenario, loop, loop_off, x_true_ref):
    """States of both runs against the references: the first steps and the whole run.

    Parameters
    ----------
    {path}
    {scenario}
    {loop}
    {loop_off}
    {x_true_ref}
    """
    model = scenario.model
    t = np.arange(loop.x.shape[0]) * model.dt
    tk = t[:-1]
    P = scenario.paper_steps
    fig, axes = plt.subplots(model.n, 2, figsize=(11, 2.6 * model.n), squeeze=False)
    for col, (kmax, title) in enumerate([(P, f"the first {P} steps ({P * model.dt:g} "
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
    _save(fig, path)


@_shared_doc
def fig_input(path, scenario, loop, loop_off):
    """Inputs of both runs, the reference input and the saturated steps.

    Parameters
    ----------
    {path}
    {scenario}
    {loop}
    {loop_off}
    """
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
    _save(fig, path)


@_shared_doc
def fig_estimates(path, scenario, loop):
    """Parameter estimate of each parameter against its true value and box.

    Parameters
    ----------
    {path}
    {scenario}
    {loop}
    """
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
    _save(fig, path)


@_shared_doc
def fig_distance(path, scenario, loops, beta_run, beta_l, lemma=None):
    """Riemannian distance of the runs with the envelopes of the rates (log scale).

    Parameters
    ----------
    {path}
    {scenario}
    loops : list of tuple
        ``(label, ClosedLoopResult, matplotlib style)``; the first one's setpoint
        changes start the envelopes.
    beta_run : float
        Rate of the first envelope.
    beta_l : float
        Robust rate ``β_ℓ`` of the second envelope.
    lemma : tuple, optional
        ``(label, bound)`` of a Lemma 1 bound to draw.
    """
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
    _save(fig, path)


@_shared_doc
def fig_heatmap(path, scenario, Rg, rates, beta_common):
    """Worst sampled rate per parameter value (two parameters only).

    Parameters
    ----------
    {path}
    {scenario}
    Rg : ndarray, shape (P, 2)
        Parameter values of a lattice.
    rates : ndarray, shape (P,)
        Worst sampled rate at each value.
    beta_common : float
        Rate of the common metric (NaN when there is none).

    Returns
    -------
    bool
        Whether a figure was written.
    """
    model = scenario.model
    g = int(round(len(Rg) ** (1 / model.l)))
    if model.l != 2:
        return False
    a = np.unique(Rg[:, 0])
    b = np.unique(Rg[:, 1])
    Z = rates.reshape(len(a), len(b)).T
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    im = ax.pcolormesh(a, b, Z, shading="nearest", cmap="viridis")
    fig.colorbar(im, ax=ax, label="worst sampled rate over held-out (x, u)")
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
    _save(fig, path)
    return True


@_shared_doc
def fig_comparison(path, scenario, loop, loop_common, x_true_ref):
    """States and distances of the learned and the common metric's runs.

    Parameters
    ----------
    {path}
    {scenario}
    {loop}
    loop_common : ClosedLoopResult
        The run with the common metric.
    {x_true_ref}
    """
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
    _save(fig, path)


@_shared_doc
def fig_noise(path, scenario, loop, x_true_ref, block):
    """Tracking error and estimate error under measurement noise (and the seeds' spread).

    Parameters
    ----------
    {path}
    {scenario}
    {loop}
    {x_true_ref}
    block : dict
        The ``noise`` block of the summary.
    """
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
    _save(fig, path)


@_shared_doc
def write_log(path, scenario, loop):
    """Per-step log of a run as CSV: x, y, x*, u*, u, r̂, d_k, d_(k+1)/d_k and the flags.

    Parameters
    ----------
    path : Path
        CSV file to write.
    {scenario}
    {loop}
    """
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
