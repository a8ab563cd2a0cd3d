"""Eigenvalue certificates of contraction on points training never saw.

For a metric ``M(x, r̂)`` and differential gain ``K(x, r̂)`` the closed-loop
differential dynamics at a point ``(x, u, r)`` of the plant are
``Φ = A + B K`` with ``A, B`` the plant's exact Jacobians at the *plant*
parameter ``r``. The rate achieved at that point is the largest ``β`` with

    Φᵀ M(x+, r̂) Φ − (1 − β) M(x, r̂) ≺ 0,

i.e. ``β = 1 − λ_max(M(x)^{-1/2} Φᵀ M(x+) Φ M(x)^{-1/2})``, computed by
:func:`ccm_casadi.rates.point_rates` (``−inf`` at a point whose metric is not
positive definite). With ``r̂ = r``
this is the nominal condition of the paper's eq. (unc ctr con); with
``r̂ ≠ r`` it is the robust condition of Proposition 1.

A metric is passed as a *batch evaluator*: a callable ``(X, R) -> (M, K)`` with
``X`` of shape ``(N, n)``, ``R`` of shape ``(N, l)``, ``M`` of shape
``(N, n, n)`` and ``K`` of shape ``(N, m, n)``. :func:`casadi_metric_batch`
makes one from any CasADi Function ``(x, r) -> (M, K)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import casadi as ca
import numpy as np

from .model import Model
from .rates import point_rates

__all__ = ["box_grid", "heldout_axis", "linearise_batch", "casadi_metric_batch",
           "contraction_rates", "grid_product", "in_state_box", "successor_inside",
           "Certificate", "certify", "RobustCertificate", "robust_rate"]

MetricBatch = Callable[[np.ndarray, np.ndarray], tuple]


def box_grid(box, counts) -> np.ndarray:
    """Lattice of ``counts[i]`` evenly spaced values in each row of ``box``.

    Parameters
    ----------
    box : array_like, shape (k, 2)
        Lower and upper bounds.
    counts : int or sequence of int
        Points per direction (one value is used for every direction).

    Returns
    -------
    ndarray, shape (prod(counts), k)
        All lattice points, first coordinate varying slowest.
    """
    box = np.asarray(box, dtype=float)
    counts = np.broadcast_to(np.asarray(counts, dtype=int), (box.shape[0],))
    axes = [np.linspace(lo, hi, c) if c > 1 else np.array([0.5 * (lo + hi)])
            for (lo, hi), c in zip(box, counts, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, box.shape[0])


def heldout_axis(train_count: int, factor: int = 3) -> int:
    """Points per direction of a held-out grid ``factor`` times denser than training.

    The count is the smallest one from ``factor * train_count + 1`` on whose
    spacing shares no interior node with the training axis (the numbers of
    intervals are coprime), so only the two end points of an axis coincide
    with training nodes.

    Parameters
    ----------
    train_count : int
        Points per direction of the training grid.
    factor : int
        Density factor (at least 3 for the certificate).

    Returns
    -------
    int
        Points per direction of the held-out grid.
    """
    count = factor * train_count + 1
    while train_count > 1 and math.gcd(count - 1, train_count - 1) != 1:
        count += 1
    return count


def linearise_batch(model: Model, X, U, R):
    """Successor state and exact Jacobians at many points.

    Parameters
    ----------
    model : Model
        The plant.
    X, U, R : array_like, shapes (N, n), (N, m), (N, l)
        States, inputs and plant parameters.

    Returns
    -------
    x_next : ndarray, shape (N, n)
    A : ndarray, shape (N, n, n)
    B : ndarray, shape (N, n, m)
    """
    X, U, R = (np.atleast_2d(np.asarray(v, dtype=float)) for v in (X, U, R))
    N = X.shape[0]
    n, m = model.n, model.m
    fn = model.linearisation.map(N)
    xn, A, B = fn(X.T, U.T, R.T)
    xn = np.array(xn).T
    # map stacks matrix outputs horizontally: (n, n*N) -> (N, n, n)
    A = np.array(A).reshape(n, N, n).transpose(1, 0, 2)
    B = np.array(B).reshape(n, N, m).transpose(1, 0, 2)
    return xn, A, B


def casadi_metric_batch(metric: ca.Function) -> MetricBatch:
    """Batch evaluator of a CasADi metric Function ``(x, r) -> (M, K)``.

    Parameters
    ----------
    metric : casadi.Function
        Inputs ``x`` (n×1) and ``r`` (l×1), outputs ``M`` (n×n) and ``K`` (m×n).

    Returns
    -------
    callable
        ``(X, R) -> (M, K)`` on arrays of shape ``(N, n)`` and ``(N, l)``.
    """
    n = metric.size1_out(0)
    m = metric.size1_out(1)

    def evaluate(X, R):
        X, R = np.atleast_2d(X), np.atleast_2d(R)
        N = X.shape[0]
        M, K = metric.map(N)(X.T, R.T)[:2]  # outputs after (M, K), if any, are not read
        M = np.array(M).reshape(n, N, n).transpose(1, 0, 2)
        K = np.array(K).reshape(m, N, n).transpose(1, 0, 2)
        return M, K

    return evaluate


def contraction_rates(metric: MetricBatch, model: Model, X, U, R_plant, R_metric=None,
                      chunk: int = 200_000, linearisation=None) -> np.ndarray:
    """Contraction rate achieved at each point.

    Parameters
    ----------
    metric : callable
        Batch evaluator ``(X, R) -> (M, K)``.
    model : Model
        The plant.
    X, U : array_like, shapes (N, n), (N, m)
        States and inputs.
    R_plant : array_like, shape (N, l)
        Parameter of the plant (the true ``r``).
    R_metric : array_like, shape (N, l), optional
        Parameter at which the metric and gain are evaluated (the estimate
        ``r̂``); defaults to ``R_plant`` (nominal condition).
    chunk : int
        Points evaluated at once, to bound memory.
    linearisation : tuple of ndarray, optional
        ``(x_next, A, B)`` of :func:`linearise_batch` at ``(X, U, R_plant)``
        when the caller has them already.

    Returns
    -------
    ndarray, shape (N,)
        ``β`` achieved at each point; the condition for a rate ``β`` holds
        where the value is larger than ``β``.
    """
    X, U, R_plant = (np.atleast_2d(np.asarray(v, dtype=float)) for v in (X, U, R_plant))
    R_metric = R_plant if R_metric is None else np.atleast_2d(np.asarray(R_metric, float))
    out = np.empty(X.shape[0])
    for s in range(0, X.shape[0], chunk):
        sl = slice(s, s + chunk)
        xn, A, B = (linearise_batch(model, X[sl], U[sl], R_plant[sl]) if linearisation is None
                    else (v[sl] for v in linearisation))
        M, K = metric(X[sl], R_metric[sl])
        M_next, _ = metric(xn, R_metric[sl])
        out[sl] = point_rates(M, M_next, A, B, K)
    return out


@dataclass
class Certificate:
    """Result of a held-out eigenvalue check at one designed rate.

    Attributes
    ----------
    beta : float
        Designed rate ``β`` that was checked.
    points : int
        Number of held-out points.
    held : int
        Points where ``λ_max(Φᵀ M(x+) Φ − (1−β) M(x)) < 0``.
    fraction : float
        ``held / points``.
    worst_rate : float
        Smallest rate achieved over the held-out points (the certified ``β``).
    worst_point : dict
        ``x``, ``u`` and ``r`` of the point achieving ``worst_rate``.
    failures : ndarray, shape (k, n + m + l)
        Up to 50 failing points ``(x, u, r)``, worst first.
    counts : dict
        Points per direction of the grid used.
    excluded : int
        Grid points left out because their successor leaves the state box.
    rates : ndarray
        Rate achieved at every checked point.
    points_xur : ndarray
        The checked points ``(x, u, r)``, one row each.
    """

    beta: float
    points: int
    held: int
    fraction: float
    worst_rate: float
    worst_point: dict
    failures: np.ndarray
    counts: dict
    excluded: int = 0
    rates: np.ndarray = None
    points_xur: np.ndarray = None


def grid_product(*blocks) -> list:
    """Cartesian product of row sets.

    Parameters
    ----------
    *blocks : ndarray
        Arrays of rows (e.g. state, input and parameter grids).

    Returns
    -------
    list of ndarray
        One array per block, each with ``prod(len(b))`` rows, so that row ``i``
        of all of them together is the ``i``-th combination (first block slowest).
    """
    grids = np.meshgrid(*[np.arange(len(b)) for b in blocks], indexing="ij")
    return [b[g.reshape(-1)] for b, g in zip(blocks, grids, strict=True)]


def in_state_box(model: Model, X) -> np.ndarray:
    """Mask of the rows of ``X`` inside the state box.

    Parameters
    ----------
    model : Model
        The plant.
    X : ndarray, shape (N, n)
        States.

    Returns
    -------
    ndarray of bool
    """
    box = model.state_box
    return np.all((X >= box[:, 0]) & (X <= box[:, 1]), axis=1)


def successor_inside(model: Model, X, U, R) -> np.ndarray:
    """Mask of the transitions ``(x, u)`` at ``r`` whose successor stays in the state box.

    Parameters
    ----------
    model : Model
        The plant.
    X, U, R : ndarray
        States, inputs and plant parameters, one row each.

    Returns
    -------
    ndarray of bool
    """
    xn, _, _ = linearise_batch(model, X, U, R)
    return in_state_box(model, xn)


def certify(metric: MetricBatch, model: Model, beta: float, x_count, u_count: int,
            r_count, successor_in_box: bool = True, parameters=None) -> Certificate:
    """Check the nominal contraction condition on a grid over ``x × u × r``.

    Parameters
    ----------
    metric : callable
        Batch evaluator ``(X, R) -> (M, K)``.
    model : Model
        The plant.
    beta : float
        Designed contraction rate ``β``.
    x_count, r_count : int or sequence of int
        Points per state and per parameter direction.
    u_count : int
        Points per input direction.
    successor_in_box : bool
        Check only transitions whose successor ``x+`` stays in the state box
        (the plant is operated inside its state constraints); the number left
        out is in ``Certificate.excluded``.
    parameters : array_like, shape (k, l), optional
        Check at these parameter values instead of the ``r_count`` grid.

    Returns
    -------
    Certificate
    """
    Xg = box_grid(model.state_box, x_count)
    Ug = box_grid(model.input_box, u_count)
    Rg = (box_grid(model.parameter_box, r_count) if parameters is None
          else np.atleast_2d(np.asarray(parameters, dtype=float)))
    X, U, R = grid_product(Xg, Ug, Rg)
    lin = linearise_batch(model, X, U, R)
    excluded = 0
    if successor_in_box:
        keep = in_state_box(model, lin[0])
        excluded = int((~keep).sum())
        X, U, R = X[keep], U[keep], R[keep]
        lin = tuple(v[keep] for v in lin)
    if X.shape[0] == 0:
        return Certificate(beta=float(beta), points=0, held=0, fraction=float("nan"),
                           worst_rate=float("nan"), worst_point={},
                           failures=np.zeros((0, model.n + model.m + model.l)), counts={},
                           excluded=excluded, rates=np.zeros(0),
                           points_xur=np.zeros((0, model.n + model.m + model.l)))
    rates = contraction_rates(metric, model, X, U, R, linearisation=lin)
    order = np.argsort(rates)
    fail = order[rates[order] <= beta][:50]
    w = order[0]
    return Certificate(
        beta=float(beta), points=int(rates.size), held=int(np.sum(rates > beta)),
        fraction=float(np.mean(rates > beta)), worst_rate=float(rates[w]),
        worst_point={"x": X[w].tolist(), "u": U[w].tolist(), "r": R[w].tolist()},
        failures=np.hstack([X[fail], U[fail], R[fail]]), excluded=excluded, rates=rates,
        points_xur=np.hstack([X, U, R]),
        counts={"x": np.broadcast_to(x_count, (model.n,)).tolist(), "u": int(u_count),
                "r": np.broadcast_to(r_count, (model.l,)).tolist()})


@dataclass
class RobustCertificate:
    """Robust rate of Proposition 1 over pairs ``(r̂, r)`` of a parameter grid.

    Attributes
    ----------
    beta_robust : float
        Largest ``β_ℓ`` such that the pair learned at ``r̂`` contracts the
        plant at ``r`` for every checked ``(x, u, r̂, r)``.
    points : int
        Number of checked points.
    worst_point : dict
        ``x``, ``u``, ``r_hat`` and ``r`` of the worst point.
    rate_by_pair : ndarray, shape (P, 2 l + 1)
        For each pair: ``r̂``, ``r`` and the worst rate over states and inputs.
    """

    beta_robust: float
    points: int
    worst_point: dict
    rate_by_pair: np.ndarray


def robust_rate(metric: MetricBatch, model: Model, x_count, u_count: int,
                r_count, successor_in_box: bool = True) -> RobustCertificate:
    """Largest ``β_ℓ`` of Proposition 1 on a grid of ``(x, u, r̂, r)``.

    Parameters
    ----------
    metric : callable
        Batch evaluator ``(X, R) -> (M, K)``.
    model : Model
        The plant.
    x_count, r_count : int or sequence of int
        Points per state and per parameter direction (every ordered pair of
        parameter grid points is checked, including the box's corners).
    u_count : int
        Points per input direction.
    successor_in_box : bool
        Check only transitions whose successor (under the plant's ``r``) stays
        in the state box.

    Returns
    -------
    RobustCertificate
    """
    Xg = box_grid(model.state_box, x_count)
    Ug = box_grid(model.input_box, u_count)
    Rg = box_grid(model.parameter_box, r_count)
    X0, U0 = grid_product(Xg, Ug)
    N0 = X0.shape[0]
    rows, worst, worst_point, total = [], np.inf, {}, 0
    # the plant's transitions depend on r only, the metric and gain at x on r̂ only
    plant = {}
    for r in Rg:
        xn, A, B = linearise_batch(model, X0, U0, np.tile(r, (N0, 1)))
        keep = in_state_box(model, xn) if successor_in_box else np.ones(N0, dtype=bool)
        plant[tuple(r)] = (keep, xn[keep], A[keep], B[keep])
    for r_hat in Rg:
        M0, K0 = metric(X0, np.tile(r_hat, (N0, 1)))
        for r in Rg:
            keep, xn, A, B = plant[tuple(r)]
            X, U = X0[keep], U0[keep]
            N = X.shape[0]
            if N == 0:
                continue
            M_next, _ = metric(xn, np.tile(r_hat, (N, 1)))
            rates = point_rates(M0[keep], M_next, A, B, K0[keep])
            total += N
            i = int(np.argmin(rates))
            rows.append(np.concatenate([r_hat, r, [rates[i]]]))
            if rates[i] < worst:
                worst = float(rates[i])
                worst_point = {"x": X[i].tolist(), "u": U[i].tolist(),
                               "r_hat": r_hat.tolist(), "r": r.tolist()}
    return RobustCertificate(beta_robust=worst, points=total, worst_point=worst_point,
                             rate_by_pair=np.array(rows))
