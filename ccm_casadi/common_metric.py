"""One common metric for the whole parameter box: the SDP baseline of the paper's claim.

The paper (Proposition 1 and the remark after it) argues that a metric and gain
depending on the parameter estimate, ``(M(x, r̂), K(x, r̂))``, are less
conservative than one pair ``(M, K)`` satisfying the contraction condition of
Theorem 2.1,

    (A + B K)ᵀ M(x+) (A + B K) − (1 − β) M(x) ≺ 0,

for every ``r`` of the box ℛ. This module computes that common pair, so the
claim can be measured rather than repeated.

Formulation
-----------
With ``W = M⁻¹`` and ``Y = K W`` the condition at a point ``(x, u, r)`` is, by
a congruence with ``W(x)`` and a Schur complement, the linear matrix inequality

    L(W, Y; β) = [[(1 − β) W(x),        (A W(x) + B Y(x))ᵀ],
                  [A W(x) + B Y(x),      W(x+)             ]] ⪰ 0,

with ``A = ∂x+/∂x`` and ``B = ∂x+/∂u`` the plant's exact Jacobians at
``(x, u, r)`` and ``x+`` the successor. By default (``degree = 0``) ``W`` and
``Y`` are constant; as an option they are polynomials of total degree
``degree`` in the state scaled to ``[-1, 1]`` (the geodesic is then no longer
the straight line). The LMI is imposed on a lattice of the state box (plus
optional extra states, e.g. the CSTR's line ``x1 = 1`` where the ``x1`` mode is
uncontrollable), of the input box and of the parameter set:

* For a constant ``W``, ``L`` is affine in ``(A, B)``. When
  :meth:`Model.affine_in_parameter` is true the LMI holds on the whole
  parameter box once it holds at its ``2^ℓ`` vertices (exact in ``r``).
  Because the plant is control-affine, ``A = ∂f/∂x + Σ_j u_j ∂g_j/∂x`` is
  affine in ``u`` and ``B`` does not depend on ``u``; ``A, B`` are
  multi-affine in ``(u, r)``, so the input box's vertices times the parameter
  box's vertices are exact in both. For ``degree = 1`` the same holds when the
  successor ``x+`` is affine in ``r`` as well (``W(x+)`` is then affine in
  ``r`` and in ``u``); for higher degrees, or when affinity fails, the
  parameter box is gridded and the result says so.
* Identical points are removed (for a constant ``W`` identical ``(A, B)``
  pairs, e.g. ``A`` does not depend on ``u`` when ``g`` is constant).
* ``I ⪯ W ⪯ κ I`` (at every state where ``W`` is evaluated) bounds the
  condition number of the metric by ``κ``. The LMI is homogeneous in
  ``(W, Y)``, so the lower bound only fixes the scale; ``κ`` bounds the
  overshoot factor ``sqrt(κ)`` between Riemannian and Euclidean distance
  (``R`` of the paper's eq. (pre exp sta)) and keeps the solver away from a
  singular ``W``. The default ``κ = 100`` (overshoot at most 10) does not bind
  for the constant metric on the CSTR: ``β_common`` is the same for ``κ = 3``
  and ``κ = 10⁴`` and ``cond(W) ≈ 1.7``. It does bind for ``degree = 1``
  (``cond ≈ 95`` at ``κ = 100``; the rate rises until ``κ ≈ 10³``, where
  ``cond ≈ 800``), so set ``kappa`` explicitly and report it there.

All LMIs are one batched PSD constraint of shape ``(N, 2n, 2n)`` built from a
constant linear map of the decision vector; ``β`` is a ``cp.Parameter``, so
the problem is compiled once and re-solved by the bisection. A β is
*feasible* only when the solver returns a solution and that pair is verified
by eigenvalues at every LMI point (its *witness rate* is at least
``β − witness_tol``); an ``optimal_inaccurate`` solve counts only when its
pair passes that check, and infeasible statuses, failed solves and solver
exceptions all count as infeasible, with the message kept. The LMIs hold at a
lattice of states (exactly in ``u`` and ``r`` where they are affine), and at
every transition of it, also those whose successor leaves the state box (the
learned pair and the verifier ask ``x+ ∈ X``; the baseline is the stricter). The SDP
status alone is not a certificate: each result is re-checked by
:func:`ccm_casadi.certificate.certify` on a held-out grid.

For a constant metric the geodesic is the straight line and the controller of
the paper's eq. (pre ctl int) is ``u = u* + K (x − x*)``; the same SDP at one
parameter value gives ``β_SDP(r)`` (:func:`sdp_rate_at`,
:func:`sdp_rate_sweep`), the best rate such a metric reaches when ``r`` is
known.
"""

from __future__ import annotations

import itertools
import time
import warnings
from dataclasses import dataclass, field, replace
from typing import Callable

import casadi as ca
import cvxpy as cp
import numpy as np

from .certificate import Certificate, box_grid, certify, grid_product, heldout_axis
from .certificate import linearise_batch as _linearise_batch
from .errors import ConfigError, SolverError
from .model import Model
from .rates import closed_loop_rates
from .values import is_integer, is_real

__all__ = [
    "CommonMetricSettings",
    "SolveRecord",
    "Bisection",
    "LmiData",
    "CommonLmi",
    "CommonMetricResult",
    "RateSweep",
    "state_line",
    "monomial_exponents",
    "lmi_points",
    "lmi_data",
    "unique_jacobians",
    "pair_rates",
    "bisect",
    "common_metric",
    "sdp_rate_at",
    "sdp_rate_sweep",
    "constant_metric_batch",
    "constant_metric_function",
    "heldout_certificate",
]

_REDUCTIONS = ("auto", "vertices", "grid")
_INFEASIBLE = (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE)
_SOLVED = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)

Progress = Callable[[str, "SolveRecord"], None]


@dataclass
class CommonMetricSettings:
    """Settings of the common-metric SDP and its bisection.

    Attributes
    ----------
    x_count : int or sequence of int
        Points per state direction of the LMI lattice (box edges included).
    u_count : int
        Points per input direction; the default 2 gives the input box's
        vertices, exact in ``u`` for a control-affine plant when
        ``degree <= 1``.
    r_mode : {"auto", "vertices", "grid"}
        How the parameter box is covered: ``"auto"`` takes the vertices when
        that is exact (see the module notes) and a grid otherwise.
    r_count : int or sequence of int
        Points per parameter direction when the box is gridded (at least 2, so
        that the corners are included).
    extra_states : array_like, shape (k, n), optional
        States added to the lattice, e.g. :func:`state_line` on a line where
        the plant loses controllability.
    degree : int
        Total degree of ``W(x)`` and ``Y(x)`` in the scaled state; 0 (default)
        is the constant metric.
    kappa : float
        Condition-number bound: ``I ⪯ W ⪯ κ I``.
    tol : float
        Bisection stops when the bracket on ``β`` is shorter than ``tol``.
    beta_low, beta_high : float
        Initial bracket of the bisection (``beta_low`` is tested first; if it
        is infeasible the result is infeasible).
    max_steps : int
        Largest number of SDP solves in one bisection.
    witness_tol : float
        A solve counts as feasible only if the returned pair's smallest rate
        over the LMI points is at least ``β − witness_tol``.
    solver : str
        CVXPY solver name.
    solver_options : dict
        Keyword options passed to the solver (e.g. Clarabel's ``tol_feas``).
    heldout_x_count : int or sequence of int, optional
        States per direction of the held-out certificate; defaults to
        ``heldout_axis(x_count)`` (3 times denser, off the LMI lattice except
        at the box's edges).
    heldout_u_count : int
        Inputs per direction of the held-out certificate.
    heldout_r_count : int or sequence of int
        Parameters per direction of the held-out certificate.

    Every value is checked when the settings are made; a bad one raises
    :class:`ccm_casadi.errors.ConfigError` naming the field.
    """

    x_count: object = 15
    u_count: int = 2
    r_mode: str = "auto"
    r_count: object = 5
    extra_states: object = None
    degree: int = 0
    kappa: float = 100.0
    tol: float = 1e-3
    beta_low: float = 0.0
    beta_high: float = 1.0
    max_steps: int = 40
    witness_tol: float = 1e-7
    solver: str = "CLARABEL"
    solver_options: dict = field(default_factory=dict)
    heldout_x_count: object = None
    heldout_u_count: int = 3
    heldout_r_count: object = 7

    def __post_init__(self):
        if self.r_mode not in _REDUCTIONS:
            raise ConfigError(f"r_mode must be one of {_REDUCTIONS}, got {self.r_mode!r}")
        for name, least in (("x_count", 1), ("r_count", 2), ("heldout_r_count", 1)):
            _check_counts(name, getattr(self, name), least)
        if self.heldout_x_count is not None:
            _check_counts("heldout_x_count", self.heldout_x_count, 1)
        for name in ("u_count", "heldout_u_count", "max_steps"):
            if not (is_integer(getattr(self, name)) and getattr(self, name) >= 1):
                raise ConfigError(f"{name} must be a positive integer, got "
                                  f"{getattr(self, name)!r}")
        if not (is_integer(self.degree) and self.degree >= 0):
            raise ConfigError(f"degree must be a non-negative integer, got {self.degree!r}")
        if not (is_real(self.kappa) and self.kappa > 1.0):
            raise ConfigError(f"kappa must be a finite number larger than 1, got {self.kappa!r}")
        if not (is_real(self.tol) and 0.0 < self.tol < 1.0):
            raise ConfigError(f"tol must lie in (0, 1), got {self.tol!r}")
        if not (is_real(self.beta_low) and is_real(self.beta_high)
                and self.beta_low < self.beta_high <= 1.0):
            raise ConfigError(f"need beta_low < beta_high <= 1, got beta_low = "
                              f"{self.beta_low!r}, beta_high = {self.beta_high!r}")
        if not (is_real(self.witness_tol) and self.witness_tol >= 0):
            raise ConfigError(f"witness_tol must be a number ≥ 0, got {self.witness_tol!r}")
        if not isinstance(self.solver, str) or not self.solver:
            raise ConfigError(f"solver must be a CVXPY solver name, got {self.solver!r}")
        if not isinstance(self.solver_options, dict):
            raise ConfigError(f"solver_options must be a dict, got {self.solver_options!r}")


def _check_counts(name: str, value, least: int) -> None:
    """An int or a sequence of ints, each at least ``least``; ConfigError otherwise."""
    values = list(value) if isinstance(value, (list, tuple, np.ndarray)) else [value]
    if not values or not all(is_integer(v) and v >= least for v in values):
        what = " (so that the box's corners are included)" if least == 2 else ""
        raise ConfigError(f"{name} must be an integer ≥ {least} or a sequence of them{what}, "
                          f"got {value!r}")


@dataclass
class SolveRecord:
    """One SDP solve at a fixed ``β``.

    Attributes
    ----------
    beta : float
        Rate at which the LMIs were posed.
    status : str
        CVXPY status, or ``"solver_error"`` when the solver raised.
    feasible : bool
        Solver returned a solution *and* its witness rate is at least
        ``β − witness_tol``.
    witness_rate : float
        Smallest rate of the returned pair over the LMI points (NaN when no
        solution was returned).
    solve_seconds : float
        Time reported by the solver.
    wall_seconds : float
        Wall time of the call, CVXPY compilation included.
    message : str
        Why a solve counts as infeasible, and solver warnings.
    """

    beta: float
    status: str
    feasible: bool
    witness_rate: float
    solve_seconds: float
    wall_seconds: float
    message: str = ""


@dataclass
class Bisection:
    """Outcome of :func:`bisect`.

    Attributes
    ----------
    beta : float
        Largest ``β`` found feasible (NaN if ``beta_low`` is infeasible).
    feasible : bool
        Whether any tested ``β`` was feasible.
    z : ndarray or None
        Decision vector returned at ``beta`` (see :class:`CommonLmi`).
    witness_rate : float
        Smallest rate of that pair over the LMI points (at least ``beta``, up
        to ``witness_tol``).
    bracket : tuple of float
        Final ``(feasible, infeasible)`` bracket; the upper end is
        ``beta_high`` when no tested value was infeasible.
    steps : list of SolveRecord
        Every solve, in order.
    """

    beta: float
    feasible: bool
    z: np.ndarray | None
    witness_rate: float
    bracket: tuple
    steps: list


def _check_progress(progress):
    if progress is not None and not callable(progress):
        raise TypeError("progress must be callable (context, SolveRecord) -> None")


def monomial_exponents(n: int, degree: int) -> np.ndarray:
    """Exponents of all monomials of ``n`` variables of total degree at most ``degree``.

    Parameters
    ----------
    n : int
        Number of variables.
    degree : int
        Largest total degree.

    Returns
    -------
    ndarray of int, shape (p, n)
        One row per monomial, the constant first, then by increasing degree.
    """
    rows = []
    for d in range(int(degree) + 1):
        for combo in itertools.combinations_with_replacement(range(n), d):
            e = np.zeros(n, dtype=int)
            for i in combo:
                e[i] += 1
            rows.append(e)
    return np.array(rows, dtype=int).reshape(-1, n)


def _basis(X, exponents, center, scale) -> np.ndarray:
    """Monomials of ``(x − center) / scale`` at each row of ``X``: shape (N, p)."""
    Z = (np.atleast_2d(np.asarray(X, float)) - center) / scale
    return np.prod(Z[:, None, :] ** exponents[None, :, :], axis=2)


def _inverse_per_point(W) -> np.ndarray:
    """``W⁻¹`` of each matrix of a stack, NaN where one is singular (that point only)."""
    try:
        return np.linalg.inv(W)
    except np.linalg.LinAlgError:
        out = np.full(W.shape, np.nan)
        for i, w in enumerate(W):
            try:
                out[i] = np.linalg.inv(w)
            except np.linalg.LinAlgError:
                pass
        return out


def pair_rates(W, Y, A, B) -> np.ndarray:
    """Contraction rate of the constant pair ``M = W⁻¹, K = Y W⁻¹`` at each ``(A, B)``.

    Parameters
    ----------
    W : array_like, shape (n, n)
        Symmetric positive definite ``M⁻¹``.
    Y : array_like, shape (m, n)
        ``K W``.
    A : array_like, shape (N, n, n)
        State Jacobians.
    B : array_like, shape (N, n, m)
        Input Jacobians.

    Returns
    -------
    ndarray, shape (N,)
        ``1 − λ_max(M^{-1/2} Φᵀ M Φ M^{-1/2})`` with ``Φ = A + B K``; ``-inf``
        everywhere when ``W`` is not positive definite.
    """
    W = np.asarray(W, float)
    W = 0.5 * (W + W.T)
    A, B = np.asarray(A, float), np.asarray(B, float)
    try:
        M = np.linalg.inv(W)
        np.linalg.cholesky(W)
    except np.linalg.LinAlgError:
        return np.full(A.shape[0], -np.inf)
    M = np.broadcast_to(0.5 * (M + M.T), A.shape)
    return closed_loop_rates(M, M, A + B @ (np.asarray(Y, float) @ np.linalg.inv(W)))


@dataclass
class LmiData:
    """Points of the LMIs: states, successors and exact Jacobians, duplicates removed.

    Attributes
    ----------
    X : ndarray, shape (N, n)
        States ``x``.
    X_next : ndarray, shape (N, n)
        Successors ``x+``.
    A : ndarray, shape (N, n, n)
        ``∂x+/∂x``.
    B : ndarray, shape (N, n, m)
        ``∂x+/∂u``.
    points : int
        Points ``x × u × r`` before removing duplicates.
    """

    X: np.ndarray
    X_next: np.ndarray
    A: np.ndarray
    B: np.ndarray
    points: int


class CommonLmi:
    """The common-metric SDP over fixed point data, compiled once, re-solved per ``β``.

    ``W(x) = Σ_k φ_k(x) W_k`` and ``Y(x) = Σ_k φ_k(x) Y_k`` with ``φ`` the
    monomials of ``exponents`` in ``(x − center) / scale``; the decision vector
    ``z`` stacks the upper triangles of the ``W_k`` and the entries of the
    ``Y_k``. With the default ``exponents`` (the constant only) this is the
    constant pair ``W``, ``Y``.

    Parameters
    ----------
    A : array_like, shape (N, n, n)
        State Jacobians at the LMI points.
    B : array_like, shape (N, n, m)
        Input Jacobians at the same points.
    kappa : float
        Condition-number bound ``I ⪯ W(x) ⪯ κ I``.
    X, X_next : array_like, shape (N, n), optional
        States and successors of the LMI points; needed when ``exponents``
        has a non-constant monomial.
    exponents : array_like of int, shape (p, n), optional
        Monomials of ``W`` and ``Y`` (see :func:`monomial_exponents`);
        default: constant.
    center, scale : array_like, shape (n,), optional
        Affine scaling of the state inside the monomials (default 0 and 1).
    bound_states : array_like, shape (Nb, n), optional
        States where ``I ⪯ W ⪯ κ I`` is imposed; default: the LMI states and
        their successors.

    Attributes
    ----------
    n_lmis : int
        Number of ``2n × 2n`` contraction LMIs (``N``).
    n_variables : int
        Scalar decision variables, ``p (n (n + 1) / 2 + m n)``.
    n_constraints : int
        Scalar constraint rows: upper triangles of all PSD blocks.
    psd_cones : int
        Number of PSD cones.
    problem : cvxpy.Problem
        The feasibility problem; ``beta`` is its only parameter.
    """

    def __init__(self, A, B, kappa: float = 100.0, X=None, X_next=None, exponents=None,
                 center=None, scale=None, bound_states=None):
        A, B = np.asarray(A, float), np.asarray(B, float)
        if A.ndim != 3 or A.shape[1] != A.shape[2] or B.ndim != 3 or B.shape[:2] != A.shape[:2]:
            raise ValueError(f"A must be (N, n, n) and B (N, n, m); got {A.shape}, {B.shape}")
        if A.shape[0] < 1:
            raise ValueError("need at least one LMI point")
        N, n, m = A.shape[0], A.shape[1], B.shape[2]
        self.A, self.B, self.kappa, self.n, self.m = A, B, float(kappa), n, m
        self.exponents = (np.zeros((1, n), dtype=int) if exponents is None
                          else np.atleast_2d(np.asarray(exponents, dtype=int)))
        self.center = np.zeros(n) if center is None else np.asarray(center, float)
        self.scale = np.ones(n) if scale is None else np.asarray(scale, float)
        constant = not np.any(self.exponents)
        if constant:
            self.X = self.X_next = np.zeros((N, n))
            bound_states = np.zeros((1, n))
        else:
            if X is None or X_next is None:
                raise ValueError("X and X_next are needed for a state-dependent W")
            self.X, self.X_next = np.asarray(X, float), np.asarray(X_next, float)
            if bound_states is None:
                bound_states = np.unique(np.vstack([self.X, self.X_next]), axis=0)
        self.bound_states = np.atleast_2d(np.asarray(bound_states, float))
        p, s = self.exponents.shape[0], n * (n + 1) // 2
        self._iu = np.triu_indices(n)
        self.n_w, self.n_y = p * s, p * m * n
        # constant linear maps z -> stacks of W(x), W(x+), Y(x), W(bounds)
        Wx = self._w_map(self.X)
        Wn = self._w_map(self.X_next)
        Yx = self._y_map(self.X)
        Wb = self._w_map(self.bound_states)
        P = np.einsum("iab,ibcj->iacj", A, Wx) + np.einsum("iab,ibcj->iacj", B, Yx)
        G0 = np.concatenate([np.concatenate([Wx, np.swapaxes(P, 1, 2)], axis=2),
                             np.concatenate([P, Wn], axis=2)], axis=1)
        G1 = np.zeros_like(G0)
        G1[:, :n, :n] = Wx
        dz = self.n_w + self.n_y
        self._maps = (Wx, Wn, Yx, Wb)
        self.z = cp.Variable(dz, name="z")
        self.beta = cp.Parameter(name="beta")
        shape = (N, 2 * n, 2 * n)
        lmi = cp.reshape(G0.reshape(-1, dz) @ self.z - self.beta * (G1.reshape(-1, dz) @ self.z),
                         shape, order="C")
        Nb = self.bound_states.shape[0]
        Wbound = cp.reshape(Wb.reshape(-1, dz) @ self.z, (Nb, n, n), order="C")
        eye = np.broadcast_to(np.eye(n), (Nb, n, n))
        constraints = [cp.PSD(lmi), cp.PSD(Wbound - eye), cp.PSD(self.kappa * eye - Wbound)]
        self.problem = cp.Problem(cp.Minimize(0), constraints)
        self.n_lmis = N
        self.n_variables = dz
        self.n_constraints = N * (2 * n) * (2 * n + 1) // 2 + Nb * n * (n + 1)
        self.psd_cones = N + 2 * Nb

    def _w_map(self, X) -> np.ndarray:
        """(Np, n, n, dz): W at each point for each unit decision vector."""
        n, s = self.n, self.n * (self.n + 1) // 2
        phi = _basis(X, self.exponents, self.center, self.scale)  # (Np, p)
        E = np.zeros((s, n, n))
        for j, (a, b) in enumerate(zip(*self._iu, strict=True)):
            E[j, a, b] = E[j, b, a] = 1.0
        Wm = np.einsum("ik,sab->iabks", phi, E).reshape(phi.shape[0], n, n, self.n_w)
        return np.concatenate([Wm, np.zeros(Wm.shape[:3] + (self.n_y,))], axis=3)

    def _y_map(self, X) -> np.ndarray:
        """(Np, m, n, dz): Y at each point for each unit decision vector."""
        n, m = self.n, self.m
        phi = _basis(X, self.exponents, self.center, self.scale)
        F = np.eye(m * n).reshape(m * n, m, n)
        Ym = np.einsum("ik,tcd->icdkt", phi, F).reshape(phi.shape[0], m, n, self.n_y)
        return np.concatenate([np.zeros(Ym.shape[:3] + (self.n_w,)), Ym], axis=3)

    def coefficients(self, z) -> tuple:
        """Coefficient matrices of ``W`` and ``Y`` from a decision vector.

        Parameters
        ----------
        z : array_like, shape (n_variables,)
            Decision vector.

        Returns
        -------
        W_k : ndarray, shape (p, n, n)
        Y_k : ndarray, shape (p, m, n)
        """
        z = np.asarray(z, float)
        n, m, p = self.n, self.m, self.exponents.shape[0]
        s = n * (n + 1) // 2
        w = z[:self.n_w].reshape(p, s)
        Wk = np.zeros((p, n, n))
        Wk[:, self._iu[0], self._iu[1]] = w
        Wk[:, self._iu[1], self._iu[0]] = w
        return Wk, z[self.n_w:].reshape(p, m, n)

    def witness_rates(self, z) -> np.ndarray:
        """Rate of the pair ``z`` at each LMI point, by eigenvalues.

        Parameters
        ----------
        z : array_like, shape (n_variables,)
            Decision vector.

        Returns
        -------
        ndarray, shape (N,)
            ``-inf`` where ``W(x)`` or ``W(x+)`` is not positive definite (at
            that point only).
        """
        Wx, Wn, Yx, _ = self._maps
        z = np.asarray(z, float)
        Wv, Wnv, Yv = Wx @ z, Wn @ z, Yx @ z
        M, Mn = _inverse_per_point(Wv), _inverse_per_point(Wnv)
        with np.errstate(invalid="ignore"):
            Phi = self.A + self.B @ (Yv @ M)
        return closed_loop_rates(M, Mn, Phi)

    def condition_number(self, z) -> float:
        """Largest ``cond(W(x))`` over the bound states.

        Parameters
        ----------
        z : array_like, shape (n_variables,)
            Decision vector.

        Returns
        -------
        float
        """
        return float(np.max(np.linalg.cond(self._maps[3] @ np.asarray(z, float))))

    def solve(self, beta: float, solver: str = "CLARABEL", solver_options: dict | None = None,
              witness_tol: float = 1e-7):
        """Solve the feasibility SDP at one ``β``.

        Parameters
        ----------
        beta : float
            Contraction rate of the LMIs.
        solver : str
            CVXPY solver name.
        solver_options : dict, optional
            Keyword options for the solver.
        witness_tol : float
            Allowed shortfall of the returned pair's verified rate below ``beta``.

        Returns
        -------
        record : SolveRecord
            Status, feasibility and timing; never raises for solver failures.
        z : ndarray or None
            Returned decision vector (``None`` when the solver returned none).

        Raises
        ------
        SolverError
            When the solver rejects its options (a configuration error, not a
            numerical failure).
        """
        self.beta.value = float(beta)
        start = time.perf_counter()
        notes = []
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                self.problem.solve(solver=solver, canon_backend="SCIPY",
                                   **(solver_options or {}))
                status = str(self.problem.status)
            except TypeError as exc:
                raise SolverError(f"solver {solver} rejected its options: {exc}") from exc
            except (cp.error.SolverError, ValueError, ArithmeticError, RuntimeError,
                    np.linalg.LinAlgError) as exc:
                status = "solver_error"
                notes.append(f"{type(exc).__name__}: {exc}")
        notes.extend(str(w.message) for w in caught)
        wall = time.perf_counter() - start
        stats = self.problem.solver_stats if status != "solver_error" else None
        seconds = float(stats.solve_time) if stats is not None and stats.solve_time else 0.0
        z = None
        witness = float("nan")
        if status in _SOLVED and self.z.value is not None:
            z = np.array(self.z.value, dtype=float)
            witness = float(np.min(self.witness_rates(z)))
        feasible = bool(np.isfinite(witness) and witness >= beta - witness_tol)
        if status in _INFEASIBLE:
            notes.insert(0, f"solver reports {status}")
        elif status in _SOLVED and not feasible:
            notes.insert(0, f"solver reports {status} but the returned pair reaches only "
                            f"{witness:.6g} < beta = {beta:.6g} at the LMI points")
        elif status not in _SOLVED and status != "solver_error":
            notes.insert(0, f"solver stopped with status {status}")
        record = SolveRecord(beta=float(beta), status=status, feasible=feasible,
                             witness_rate=witness, solve_seconds=seconds, wall_seconds=wall,
                             message="; ".join(notes))
        return record, z


def bisect(lmi: CommonLmi, settings: CommonMetricSettings | None = None,
           progress: Progress | None = None, context: str = "") -> Bisection:
    """Largest feasible ``β`` of a :class:`CommonLmi` by bisection.

    Parameters
    ----------
    lmi : CommonLmi
        The compiled SDP.
    settings : CommonMetricSettings, optional
        Bracket, tolerance, step limit and solver; defaults if omitted.
    progress : callable, optional
        Called as ``progress(context, record)`` after each solve.
    context : str
        Label passed to ``progress``.

    Returns
    -------
    Bisection
        ``beta`` is NaN and ``feasible`` false if ``settings.beta_low`` is
        infeasible; solver failures count as infeasible, never raise.
    """
    s = settings if settings is not None else CommonMetricSettings()
    _check_progress(progress)
    steps = []

    def run(beta):
        record, z = lmi.solve(beta, s.solver, s.solver_options, s.witness_tol)
        steps.append(record)
        if progress is not None:
            progress(context, record)
        return record, z

    record, z = run(s.beta_low)
    if not record.feasible:
        return Bisection(beta=float("nan"), feasible=False, z=None,
                         witness_rate=record.witness_rate, bracket=(float("nan"), s.beta_low),
                         steps=steps)
    lo, hi, best = s.beta_low, s.beta_high, (z, record.witness_rate)
    while hi - lo > s.tol and len(steps) < s.max_steps:
        mid = 0.5 * (lo + hi)
        record, z = run(mid)
        if record.feasible:
            lo, best = mid, (z, record.witness_rate)
        else:
            hi = mid
    return Bisection(beta=float(lo), feasible=True, z=best[0], witness_rate=best[1],
                     bracket=(float(lo), float(hi)), steps=steps)


def state_line(model: Model, index: int, value: float, count: int) -> np.ndarray:
    """States on the hyperplane ``x[index] = value`` across the state box.

    Parameters
    ----------
    model : Model
        The plant (gives the state box).
    index : int
        State held fixed.
    value : float
        Its value (inside the box).
    count : int
        Points per free direction (a lattice when ``n > 2``).

    Returns
    -------
    ndarray, shape (count^(n-1), n)
        The states, e.g. for ``extra_states``.
    """
    box = model.state_box
    if not (box[index, 0] <= value <= box[index, 1]):
        raise ValueError(f"value {value} lies outside the box of state {index}")
    free = [i for i in range(model.n) if i != index]
    out = np.full((int(count) ** len(free), model.n), float(value))
    if free:
        out[:, free] = box_grid(box[free], count)
    return out


def lmi_points(model: Model, settings: CommonMetricSettings, r_points) -> tuple:
    """Product grid ``x × u × r`` on which the LMIs are imposed.

    Parameters
    ----------
    model : Model
        The plant.
    settings : CommonMetricSettings
        Gives the state lattice, extra states and input points.
    r_points : array_like, shape (P, l)
        Parameter values.

    Returns
    -------
    X, U, R : ndarray, shapes (N, n), (N, m), (N, l)
        Every combination of a state, an input and a parameter value.
    """
    Xg = box_grid(model.state_box, settings.x_count)
    if settings.extra_states is not None:
        extra = np.atleast_2d(np.asarray(settings.extra_states, float))
        if extra.shape[1] != model.n:
            raise ValueError(f"extra_states must have {model.n} columns, got {extra.shape}")
        Xg = np.unique(np.vstack([Xg, extra]), axis=0)
    Ug = box_grid(model.input_box, settings.u_count)
    Rg = np.atleast_2d(np.asarray(r_points, float))
    if Rg.shape[1] != model.l:
        raise ValueError(f"parameter points must have {model.l} columns, got {Rg.shape}")
    X, U, R = grid_product(Xg, Ug, Rg)
    return X, U, R


def lmi_data(model: Model, X, U, R, constant: bool = True) -> LmiData:
    """Successors and exact Jacobians at the points, duplicates removed.

    Parameters
    ----------
    model : Model
        The plant.
    X, U, R : array_like, shapes (N, n), (N, m), (N, l)
        Points.
    constant : bool
        For a constant ``W`` only ``(A, B)`` enters the LMI, so identical
        ``(A, B)`` pairs are merged; otherwise identical ``(x, x+, A, B)``.

    Returns
    -------
    LmiData
    """
    X = np.atleast_2d(np.asarray(X, float))
    Xn, A, B = _linearise_batch(model, X, U, R)
    N = X.shape[0]
    blocks = [A.reshape(N, -1), B.reshape(N, -1)] if constant else [
        X, Xn, A.reshape(N, -1), B.reshape(N, -1)]
    rows, index = np.unique(np.hstack(blocks), axis=0, return_index=True)
    if not np.all(np.isfinite(rows)):
        raise ValueError("the plant's Jacobians or successors are not finite at some LMI points")
    index = np.sort(index)
    return LmiData(X=X[index], X_next=Xn[index], A=A[index], B=B[index], points=N)


def unique_jacobians(model: Model, X, U, R) -> tuple:
    """Exact Jacobians at the points, with identical ``(A, B)`` pairs removed.

    Parameters
    ----------
    model : Model
        The plant.
    X, U, R : array_like, shapes (N, n), (N, m), (N, l)
        Points.

    Returns
    -------
    A : ndarray, shape (N', n, n)
    B : ndarray, shape (N', n, m)
    """
    data = lmi_data(model, X, U, R, constant=True)
    return data.A, data.B


def constant_metric_batch(M, K) -> Callable:
    """Batch evaluator of a constant pair, for :func:`certificate.contraction_rates`.

    Parameters
    ----------
    M : array_like, shape (n, n)
        Constant metric.
    K : array_like, shape (m, n)
        Constant differential gain.

    Returns
    -------
    callable
        ``(X (N, n), R (N, l)) -> (M (N, n, n), K (N, m, n))``, the same pair
        whatever ``x`` and ``r``.
    """
    M, K = np.array(M, dtype=float), np.array(K, dtype=float)

    def evaluate(X, R):
        N = np.atleast_2d(X).shape[0]
        return np.broadcast_to(M, (N,) + M.shape).copy(), np.broadcast_to(K, (N,) + K.shape).copy()

    return evaluate


def constant_metric_function(M, K, l: int, name: str = "common_metric") -> ca.Function:
    """CasADi Function ``(x, r) -> (M, K)`` of a constant pair.

    Parameters
    ----------
    M : array_like, shape (n, n)
        Constant metric.
    K : array_like, shape (m, n)
        Constant differential gain.
    l : int
        Length of the (ignored) parameter input ``r``.
    name : str
        Name of the Function.

    Returns
    -------
    casadi.Function
        Inputs ``x`` (n×1) and ``r`` (l×1), outputs ``M`` and ``K``: the
        signature of the learned metric, so the same geodesic controller runs
        with it (the geodesic is then the straight line).
    """
    M, K = np.asarray(M, dtype=float), np.asarray(K, dtype=float)
    x, r = ca.SX.sym("x", M.shape[0]), ca.SX.sym("r", int(l))
    return ca.Function(name, [x, r], [ca.SX(ca.DM(M)), ca.SX(ca.DM(K))], ["x", "r"], ["M", "K"])


@dataclass
class CommonMetricResult:
    """A common metric ``M = W⁻¹`` and gain ``K = Y W⁻¹`` with its largest feasible rate.

    Attributes
    ----------
    beta : float
        Largest ``β`` for which the LMIs were found feasible (bisection lower
        end; NaN when infeasible at ``settings.beta_low``).
    feasible : bool
        Whether a pair was found.
    W, Y, M, K : ndarray or None
        The constant pair (``None`` when infeasible or when ``degree > 0``).
    W_coefficients : ndarray or None, shape (p, n, n)
        ``W(x) = Σ_k φ_k(x) W_k`` with ``φ`` the monomials of ``exponents`` in
        ``(x − state_center) / state_scale``.
    Y_coefficients : ndarray or None, shape (p, m, n)
        Same for ``Y(x)``.
    exponents : ndarray of int, shape (p, n)
        Monomials of ``W`` and ``Y``.
    state_center, state_scale : ndarray, shape (n,)
        Scaling of the state inside the monomials (centre and half-width of the
        state box).
    degree : int
        Total degree of ``W`` and ``Y`` (0: constant).
    witness_rate : float
        Smallest rate of the pair over the LMI points, by eigenvalues.
    bracket : tuple of float
        Final bisection bracket ``(feasible, infeasible)``.
    condition_number : float
        Largest ``cond(W)`` over the states where it was bounded (at most
        ``kappa`` up to solver tolerance).
    kappa : float
        Condition-number bound used.
    reduction : str
        ``"vertices"`` (LMIs at the parameter box's vertices), ``"grid"`` (``r``
        gridded, not exact) or ``"fixed"`` (one parameter value,
        :func:`sdp_rate_at`).
    exact_in_parameter : bool
        Whether the LMIs at the chosen parameter points imply them on the whole
        box (``reduction == "vertices"`` with the affinity conditions met).
    affine_in_parameter : bool
        Result of :meth:`Model.affine_in_parameter`.
    parameter_points : ndarray, shape (P, l)
        Parameter values at which the LMIs were imposed.
    points : int
        LMI points ``x × u × r`` before removing duplicates.
    n_lmis : int
        LMIs in the SDP.
    n_variables : int
        Scalar decision variables.
    n_constraints : int
        Scalar constraint rows (upper triangles of all PSD blocks).
    psd_cones : int
        Number of PSD cones.
    steps : list of SolveRecord
        Every solve of the bisection.
    solve_seconds : float
        Total time reported by the solver.
    wall_seconds : float
        Wall time: Jacobians, compilation and all solves.
    message : str
        How ``r`` and ``u`` were covered, and why the result is infeasible if
        it is.
    certificate : Certificate or None
        Held-out eigenvalue check at ``beta`` (see :func:`heldout_certificate`).
    n, m, l : int
        Dimensions of the plant.
    settings : CommonMetricSettings
        Settings used.
    """

    beta: float
    feasible: bool
    W: np.ndarray | None
    Y: np.ndarray | None
    M: np.ndarray | None
    K: np.ndarray | None
    W_coefficients: np.ndarray | None
    Y_coefficients: np.ndarray | None
    exponents: np.ndarray
    state_center: np.ndarray
    state_scale: np.ndarray
    degree: int
    witness_rate: float
    bracket: tuple
    condition_number: float
    kappa: float
    reduction: str
    exact_in_parameter: bool
    affine_in_parameter: bool
    parameter_points: np.ndarray
    points: int
    n_lmis: int
    n_variables: int
    n_constraints: int
    psd_cones: int
    steps: list
    solve_seconds: float
    wall_seconds: float
    message: str
    certificate: Certificate | None
    n: int
    m: int
    l: int  # noqa: E741 - the paper's symbol
    settings: CommonMetricSettings

    @property
    def statuses(self) -> list:
        """Solver status of each bisection step, in order."""
        return [s.status for s in self.steps]

    @property
    def bisection_steps(self) -> int:
        """Number of SDP solves."""
        return len(self.steps)

    def metric_batch(self) -> Callable:
        """Batch evaluator ``(X, R) -> (M, K)`` of the pair, for the certificate.

        Returns
        -------
        callable
            ``(X (N, n), R (N, l)) -> (M (N, n, n), K (N, m, n))``; ``R`` is
            ignored.
        """
        self._require()
        if self.degree == 0:
            return constant_metric_batch(self.M, self.K)
        Wk, Yk = self.W_coefficients, self.Y_coefficients
        e, c, h = self.exponents, self.state_center, self.state_scale

        def evaluate(X, R):
            phi = _basis(X, e, c, h)
            W = np.einsum("ik,kab->iab", phi, Wk)
            M = np.linalg.inv(W)
            M = 0.5 * (M + np.swapaxes(M, 1, 2))
            return M, np.einsum("ik,kab->iab", phi, Yk) @ np.linalg.inv(W)

        return evaluate

    def casadi_function(self, name: str = "common_metric") -> ca.Function:
        """CasADi Function ``(x, r) -> (M, K)`` of the pair (the learned metric's signature).

        Parameters
        ----------
        name : str
            Name of the Function.

        Returns
        -------
        casadi.Function
            Constant outputs when ``degree == 0`` (see
            :func:`constant_metric_function`); otherwise ``M = W(x)⁻¹`` and
            ``K = Y(x) W(x)⁻¹`` in CasADi symbols.
        """
        self._require()
        if self.degree == 0:
            return constant_metric_function(self.M, self.K, self.l, name)
        x, r = ca.SX.sym("x", self.n), ca.SX.sym("r", self.l)
        z = (x - ca.DM(self.state_center)) / ca.DM(self.state_scale)
        W = ca.SX.zeros(self.n, self.n)
        Y = ca.SX.zeros(self.m, self.n)
        for k, e in enumerate(self.exponents):
            phi = ca.SX(1.0)
            for i, power in enumerate(e):
                phi = phi * z[i] ** int(power)
            W = W + phi * ca.DM(self.W_coefficients[k])
            Y = Y + phi * ca.DM(self.Y_coefficients[k])
        M = ca.inv(W)
        return ca.Function(name, [x, r], [0.5 * (M + M.T), ca.mtimes(Y, M)],
                           ["x", "r"], ["M", "K"])

    def control(self, x, x_ref, u_ref) -> np.ndarray:
        """Control law ``u = u* + K (x − x*)`` of a constant metric (straight geodesic).

        Parameters
        ----------
        x : array_like, shape (n,)
            Current state.
        x_ref : array_like, shape (n,)
            Reference state ``x*``.
        u_ref : array_like, shape (m,)
            Reference input ``u*``.

        Returns
        -------
        ndarray, shape (m,)
            Unsaturated input.
        """
        self._require()
        if self.degree != 0:
            raise ValueError("u = u* + K (x - x*) holds for a constant metric only; use the "
                             "geodesic controller with casadi_function()")
        dx = np.asarray(x, float).reshape(-1) - np.asarray(x_ref, float).reshape(-1)
        return np.asarray(u_ref, float).reshape(-1) + self.K @ dx

    def _require(self):
        if not self.feasible:
            raise ValueError(f"no common pair was found: {self.message}")


def _solve_on(model, settings, R_used, reduction, exact, message, progress, context,
              check) -> CommonMetricResult:
    t0 = time.perf_counter()
    s = settings
    constant = s.degree == 0
    X, U, R = lmi_points(model, s, R_used)
    data = lmi_data(model, X, U, R, constant=constant)
    box = model.state_box
    center, scale = 0.5 * (box[:, 0] + box[:, 1]), 0.5 * (box[:, 1] - box[:, 0])
    exponents = monomial_exponents(model.n, s.degree)
    lmi = CommonLmi(data.A, data.B, s.kappa, data.X, data.X_next, exponents, center, scale)
    outcome = bisect(lmi, s, progress, context)
    W = Y = M = K = Wk = Yk = None
    cond = float("nan")
    if outcome.feasible:
        Wk, Yk = lmi.coefficients(outcome.z)
        cond = lmi.condition_number(outcome.z)
        if constant:
            W, Y = Wk[0], Yk[0]
            M = np.linalg.inv(W)
            M = 0.5 * (M + M.T)
            K = Y @ np.linalg.inv(W)
    else:
        last = outcome.steps[-1]
        message += f"; infeasible at beta = {last.beta:.6g} ({last.message or last.status})"
    result = CommonMetricResult(
        beta=outcome.beta, feasible=outcome.feasible, W=W, Y=Y, M=M, K=K, W_coefficients=Wk,
        Y_coefficients=Yk, exponents=exponents, state_center=center, state_scale=scale,
        degree=int(s.degree), witness_rate=outcome.witness_rate, bracket=outcome.bracket,
        condition_number=cond, kappa=s.kappa, reduction=reduction, exact_in_parameter=exact,
        affine_in_parameter=bool(model.affine_in_parameter()),
        parameter_points=np.atleast_2d(R_used), points=data.points, n_lmis=lmi.n_lmis,
        n_variables=lmi.n_variables, n_constraints=lmi.n_constraints, psd_cones=lmi.psd_cones,
        steps=outcome.steps, solve_seconds=float(sum(r.solve_seconds for r in outcome.steps)),
        wall_seconds=time.perf_counter() - t0, message=message, certificate=None,
        n=model.n, m=model.m, l=model.l, settings=s)
    if check and result.feasible:
        result.certificate = heldout_certificate(result, model)
    return result


def _input_note(settings) -> str:
    if settings.degree <= 1 and settings.u_count >= 2:
        return "input box vertices included, exact in u (control-affine plant)"
    return f"{settings.u_count} input value(s) per direction, not exact in u"


def common_metric(model: Model, settings: CommonMetricSettings | None = None,
                  progress: Progress | None = None, check: bool = True) -> CommonMetricResult:
    """One pair ``(M, K)`` for the whole parameter box, with its largest ``β``.

    Parameters
    ----------
    model : Model
        The plant.
    settings : CommonMetricSettings, optional
        Grids, degree, ``κ``, bisection and solver; defaults if omitted.
    progress : callable, optional
        Called as ``progress("common", record)`` after each SDP solve.
    check : bool
        Re-check the pair on the held-out grid (:func:`heldout_certificate`)
        and store it in ``result.certificate``.

    Returns
    -------
    CommonMetricResult
        ``reduction`` and ``exact_in_parameter`` say whether the parameter box
        was covered exactly by its vertices or by a grid.
    """
    s = settings if settings is not None else CommonMetricSettings()
    _check_progress(progress)
    affine = bool(model.affine_in_parameter())
    if s.degree == 0:
        exact_ok, why = affine, "A, B affine in r" if affine else "A, B not affine in r"
    elif s.degree == 1:
        exact_ok = model.affine_in_parameter(include_successor=True)
        why = "A, B and x+ affine in r" if exact_ok else "x+ or A, B not affine in r"
    else:
        exact_ok, why = False, f"W of degree {s.degree} is not affine in r"
    box = model.parameter_box
    if s.r_mode == "vertices" or (s.r_mode == "auto" and exact_ok):
        R_used, reduction = box_grid(box, 2), "vertices"
        exact = exact_ok
        message = (f"{why}: LMIs at the {len(R_used)} vertices of the parameter box, "
                   + ("exact in r" if exact else "NOT exact in r (vertices forced by r_mode)"))
    else:
        R_used, reduction, exact = box_grid(box, s.r_count), "grid", False
        why = why if not exact_ok else "grid forced by r_mode"
        message = (f"{why}: LMIs on a grid of {len(R_used)} parameter values "
                   "(corners included), not exact between them")
    message += "; " + _input_note(s)
    return _solve_on(model, s, R_used, reduction, exact, message, progress, "common", check)


def sdp_rate_at(model: Model, r, settings: CommonMetricSettings | None = None,
                progress: Progress | None = None, check: bool = True) -> CommonMetricResult:
    """``β_SDP(r)``: the best rate of the metric class when the parameter is known.

    Parameters
    ----------
    model : Model
        The plant.
    r : array_like, shape (l,)
        Parameter value.
    settings : CommonMetricSettings, optional
        State and input grids, degree, ``κ``, bisection and solver.
    progress : callable, optional
        Called as ``progress("r=(...)", record)`` after each SDP solve.
    check : bool
        Re-check the pair at ``r`` on the held-out state and input grid.

    Returns
    -------
    CommonMetricResult
        With ``reduction == "fixed"``.
    """
    s = settings if settings is not None else CommonMetricSettings()
    _check_progress(progress)
    r = np.asarray(r, float).reshape(1, -1)
    if r.shape[1] != model.l:
        raise ValueError(f"r must have {model.l} entries, got {r.shape[1]}")
    label = "r=(" + ", ".join(f"{v:.6g}" for v in r[0]) + ")"
    message = f"one parameter value {label}; " + _input_note(s)
    return _solve_on(model, s, r, "fixed", True, message, progress, label, check)


@dataclass
class RateSweep:
    """``β_SDP(r)`` on a set of parameter values.

    Attributes
    ----------
    R : ndarray, shape (P, l)
        Parameter values (a lattice of the box including its corners, then any
        extra values).
    beta : ndarray, shape (P,)
        ``β_SDP`` at each value (NaN where infeasible at ``beta_low``).
    is_corner : ndarray of bool, shape (P,)
        Whether each value is a corner of the parameter box.
    results : list of CommonMetricResult
        Full result at each value.
    """

    R: np.ndarray
    beta: np.ndarray
    is_corner: np.ndarray
    results: list

    @property
    def feasible(self) -> np.ndarray:
        """Mask of the values where a pair was found at ``settings.beta_low`` or above."""
        return np.isfinite(self.beta)

    @property
    def feasible_count(self) -> int:
        """Number of values where a pair was found (``beta_range`` covers only these)."""
        return int(np.sum(self.feasible))

    @property
    def beta_low(self) -> float:
        """Lower end of the bisection bracket: an infeasible value has ``β_SDP`` below it."""
        return float(self.results[0].settings.beta_low) if self.results else float("nan")

    @property
    def resolution(self) -> float:
        """Largest final bracket width ``hi − lo`` over the feasible values."""
        widths = [r.bracket[1] - r.bracket[0] for r in self.results if r.feasible]
        return float(max(widths)) if widths else float("nan")

    @property
    def beta_range(self) -> tuple:
        """``(min, max)`` of ``β_SDP`` over the feasible values (see :attr:`feasible_count`)."""
        b = self.beta[np.isfinite(self.beta)]
        return (float(b.min()), float(b.max())) if b.size else (float("nan"), float("nan"))

    @property
    def solve_seconds(self) -> float:
        """Total solver time over all values."""
        return float(sum(r.solve_seconds for r in self.results))


def sdp_rate_sweep(model: Model, r_count=3, extra=None,
                   settings: CommonMetricSettings | None = None,
                   progress: Progress | None = None, check: bool = False) -> RateSweep:
    """``β_SDP(r)`` on a lattice of the parameter box that includes its corners.

    Parameters
    ----------
    model : Model
        The plant.
    r_count : int or sequence of int
        Points per parameter direction (at least 2: the corners are included).
    extra : array_like, shape (k, l), optional
        Further parameter values, e.g. the true one.
    settings : CommonMetricSettings, optional
        State and input grids, degree, ``κ``, bisection and solver.
    progress : callable, optional
        Called as ``progress("r=(...)", record)`` after each SDP solve.
    check : bool
        Re-check each pair on the held-out grid at its ``r``.

    Returns
    -------
    RateSweep
    """
    if np.any(np.asarray(r_count) < 2):
        raise ValueError("r_count must be at least 2 so that the box's corners are included")
    box = model.parameter_box
    R = box_grid(box, r_count)
    if extra is not None:
        R = np.vstack([R, np.atleast_2d(np.asarray(extra, float))])
    corner = np.all(np.isclose(R, box[:, 0]) | np.isclose(R, box[:, 1]), axis=1)
    results = [sdp_rate_at(model, r, settings, progress, check) for r in R]
    return RateSweep(R=R, beta=np.array([r.beta for r in results]), is_corner=corner,
                     results=results)


def _heldout_counts(train, factor=3):
    train = np.atleast_1d(np.asarray(train, dtype=int))
    out = [heldout_axis(int(c), factor) for c in train]
    return out[0] if len(out) == 1 else out


def heldout_certificate(result: CommonMetricResult, model: Model, beta: float | None = None,
                        x_count=None, u_count: int | None = None, r_count=None) -> Certificate:
    """Eigenvalue certificate of a common pair on a held-out grid.

    Parameters
    ----------
    result : CommonMetricResult
        A feasible result.
    model : Model
        The plant.
    beta : float, optional
        Rate checked; defaults to ``result.beta``.
    x_count : int or sequence of int, optional
        Held-out states per direction; defaults to
        ``settings.heldout_x_count`` or ``heldout_axis(settings.x_count)``.
    u_count : int, optional
        Held-out inputs per direction; defaults to ``settings.heldout_u_count``.
    r_count : int or sequence of int, optional
        Held-out parameters per direction; defaults to
        ``settings.heldout_r_count``. Ignored for a ``"fixed"`` result, which
        is checked at its own parameter value only.

    Returns
    -------
    Certificate
        From :func:`certificate.certify` over ``x × u × r`` (``"vertices"`` and
        ``"grid"`` results), or the same check at the one parameter value.
    """
    result._require()
    s = result.settings
    beta = result.beta if beta is None else float(beta)
    if x_count is None:
        x_count = s.heldout_x_count if s.heldout_x_count is not None else _heldout_counts(
            s.x_count)
    u_count = s.heldout_u_count if u_count is None else int(u_count)
    r_count = s.heldout_r_count if r_count is None else r_count
    metric = result.metric_batch()
    if result.reduction != "fixed":
        return certify(metric, model, beta, x_count, u_count, r_count)
    # one parameter value, every transition of the state and input grid
    fixed = certify(metric, model, beta, x_count, u_count, None, successor_in_box=False,
                    parameters=result.parameter_points[:1])
    return replace(fixed, counts=dict(fixed.counts, r="fixed"))
