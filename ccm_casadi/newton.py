"""Small dense Newton solvers for the online steps (IPOPT stays the fallback).

The online problems are tiny (2 to 8 unknowns on the paper's CSTR) and are
solved again and again from a warm start next to the answer, where IPOPT's
fixed cost per call (its setup, the barrier's iterations, the statistics)
dominates. Two Newton methods over CasADi Functions do the same work in a few
evaluations:

* :func:`projected_newton`: a bound-constrained minimisation, Bertsekas'
  projected Newton method (Newton step on the variables that are not held at
  a bound by the gradient, projection on the box, Armijo backtracking along
  the projection arc). Used by the moving-horizon estimator.
* :func:`kkt_newton`: an equality-constrained minimisation, Newton's method on
  the KKT conditions from a warm primal-dual point, accepted only when the
  answer lies strictly inside the bounds and the reduced Hessian is positive
  definite (a strict local minimiser with no active bound). Used by the
  reference generator.

Both return a :class:`NewtonResult` and never raise for numerical reasons: a
caller that gets ``success=False`` solves the problem with IPOPT instead.
Both are deterministic and hold no state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["NewtonResult", "projected_newton", "kkt_newton"]


@dataclass(frozen=True)
class NewtonResult:
    """Outcome of one Newton solve.

    Parameters
    ----------
    x : numpy.ndarray
        The last iterate (the solution when ``success``).
    f : float
        The objective at ``x``.
    success : bool
        Whether the method converged to a point it can vouch for.
    status : str
        ``"converged"`` or the reason of the failure.
    iterations : int
        Newton iterations (function evaluations for :func:`projected_newton`
        may be more, with backtracking).
    multipliers : numpy.ndarray or None
        Multipliers of the equality constraints (:func:`kkt_newton` only).
    """

    x: np.ndarray
    f: float
    success: bool
    status: str
    iterations: int
    multipliers: np.ndarray | None = None


def _newton_direction(H, g, free):
    """``-H_FF⁻¹ g_F`` on the free variables (None if ``H_FF`` is not positive definite)."""
    d = np.zeros_like(g)
    if not np.any(free):
        return d
    Hf = H[np.ix_(free, free)]
    try:
        L = np.linalg.cholesky(0.5 * (Hf + Hf.T))
    except np.linalg.LinAlgError:
        return None
    d[free] = -np.linalg.solve(L.T, np.linalg.solve(L, g[free]))
    return d


def projected_newton(fgh, x0, lower, upper, max_iter: int = 30, step_tol: float = 1e-11,
                     max_backtracks: int = 30, armijo: float = 1e-4) -> NewtonResult:
    """Minimise a smooth function over a box by the projected Newton method.

    Parameters
    ----------
    fgh : callable
        ``fgh(x) -> (f, g, H)``: value, gradient and (dense, symmetric) Hessian.
    x0 : array_like, shape (k,)
        Start (projected on the box first).
    lower, upper : array_like, shape (k,)
        The box.
    max_iter : int
        Newton iterations before giving up.
    step_tol : float
        Converged when a full step moves no variable by more than
        ``step_tol (1 + |x|)``; near a minimiser Newton's method converges
        quadratically, so what is left is far below this.
    max_backtracks : int
        Halvings of the step in one line search before giving up.
    armijo : float
        Sufficient-decrease constant of the line search.

    Returns
    -------
    NewtonResult
        ``success=False`` when the reduced Hessian is not positive definite,
        a value is not finite, the line search fails or ``max_iter`` is reached.
    """
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    x = np.clip(np.asarray(x0, float).copy(), lo, hi)
    f, g, H = fgh(x)
    for it in range(1, max_iter + 1):
        if not (np.isfinite(f) and np.all(np.isfinite(g)) and np.all(np.isfinite(H))):
            return NewtonResult(x, f, False, "non-finite value", it - 1)
        held = ((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0))
        d = _newton_direction(H, g, ~held)
        if d is None:
            return NewtonResult(x, f, False, "Hessian not positive definite", it - 1)
        scale = step_tol * (1.0 + np.abs(x))
        if np.all(np.abs(d) <= scale):
            return NewtonResult(x, f, True, "converged", it - 1)
        alpha = 1.0
        for _ in range(max_backtracks + 1):
            xt = np.clip(x + alpha * d, lo, hi)
            ft, gt, Ht = fgh(xt)
            if np.isfinite(ft) and ft <= f + armijo * float(g @ (xt - x)):
                break
            alpha *= 0.5
        else:
            if np.all(np.abs(d) <= 1e3 * scale):  # round-off: no decrease is measurable
                return NewtonResult(x, f, True, "converged", it)
            return NewtonResult(x, f, False, "line search failed", it)
        moved = np.abs(xt - x)
        x, f, g, H = xt, ft, gt, Ht
        if alpha == 1.0 and np.all(moved <= scale):
            return NewtonResult(x, f, True, "converged", it)
    return NewtonResult(x, f, False, f"no convergence in {max_iter} iterations", max_iter)


def kkt_newton(kkt, z0, lam0, lower, upper, max_iter: int = 20, step_tol: float = 1e-12,
               bound_margin: float = 1e-8) -> NewtonResult:
    """Newton's method on the KKT conditions of ``min f(z)`` s.t. ``c(z) = 0``.

    Parameters
    ----------
    kkt : callable
        ``kkt(z, lam) -> (f, ∇f, c, J, H)`` with ``J = ∂c/∂z`` and ``H`` the
        Hessian of the Lagrangian ``f + lamᵀ c``.
    z0 : array_like, shape (k,)
        Primal start (a previous solution).
    lam0 : array_like, shape (q,)
        Multipliers at the start.
    lower, upper : array_like, shape (k,)
        Bounds of ``z``; the answer is refused if it lies within
        ``bound_margin`` of one (a bound may then be active: IPOPT decides).
    max_iter : int
        Newton iterations before giving up.
    step_tol : float
        Converged when a step moves no variable by more than ``step_tol (1 + |z|)``.
    bound_margin : float
        Distance from the bounds below which the answer is refused.

    Returns
    -------
    NewtonResult
        With the multipliers; ``success=False`` if the KKT matrix is singular,
        a value is not finite, the answer is at a bound, the reduced Hessian
        is not positive definite or ``max_iter`` is reached.
    """
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    z, lam = np.asarray(z0, float).copy(), np.asarray(lam0, float).copy()
    k, q = z.size, lam.size
    dz = np.full(k, np.inf)
    for it in range(max_iter + 1):
        f, grad, c, J, H = kkt(z, lam)
        if not all(np.all(np.isfinite(a)) for a in (f, grad, c, J, H)):
            return NewtonResult(z, float(f), False, "non-finite value", it, lam)
        if np.all(np.abs(dz) <= step_tol * (1.0 + np.abs(z))):
            break
        if it == max_iter:
            return NewtonResult(z, float(f), False, f"no convergence in {max_iter} iterations",
                                it, lam)
        A = np.block([[H, J.T], [J, np.zeros((q, q))]])
        try:
            sol = np.linalg.solve(A, -np.concatenate([grad, c]))
        except np.linalg.LinAlgError:
            return NewtonResult(z, float(f), False, "singular KKT matrix", it, lam)
        dz, lam = sol[:k], sol[k:]
        z = z + dz
    if np.any(z <= lo + bound_margin) or np.any(z >= hi - bound_margin):
        return NewtonResult(z, float(f), False, "a bound may be active", it, lam)
    null = np.linalg.qr(J.T, mode="complete")[0][:, q:]
    if null.size and np.min(np.linalg.eigvalsh(null.T @ H @ null)) <= 0:
        return NewtonResult(z, float(f), False, "reduced Hessian not positive definite", it, lam)
    return NewtonResult(z, float(f), True, "converged", it, lam)
