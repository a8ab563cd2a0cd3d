"""The contraction rate at a point: one NumPy kernel for every module.

At a point with metric ``M0 = M(x)``, successor metric ``M1 = M(x+)`` and
closed-loop differential dynamics ``Φ = A + B K`` the rate is the largest
``β`` with

    (1 − β) M0 − Φᵀ M1 Φ ⪰ 0,

a generalised eigenvalue: ``β = 1 − λ_max(Φᵀ M1 Φ, M0)``
``= 1 − λ_max(L⁻¹ Φᵀ M1 Φ L⁻ᵀ)`` with ``M0 = L Lᵀ``.

The grid certificate (:mod:`ccm_casadi.certificate`), the common-metric SDP's
witness check (:mod:`ccm_casadi.common_metric`) and the verifier's point
evaluations all call :func:`point_rates`. A point where ``M0`` or ``M1`` is not
positive definite, or where an input is not finite, has no rate: it gets
``−inf`` *at that point only*, the other points of the batch keep their rates.
"""

from __future__ import annotations

import numpy as np

__all__ = ["point_rates", "closed_loop_rates"]


def _sym(a: np.ndarray) -> np.ndarray:
    return 0.5 * (a + np.swapaxes(a, -1, -2))


def _finite(a: np.ndarray) -> np.ndarray:
    return np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1)


def closed_loop_rates(M0, M1, Phi) -> np.ndarray:
    """``1 − λ_max(Φᵀ M1 Φ, M0)`` per point, for a given ``Φ``.

    Parameters
    ----------
    M0 : array_like, shape (N, n, n)
        Metric at the states (symmetrised here).
    M1 : array_like, shape (N, n, n)
        Metric at the successors (symmetrised here).
    Phi : array_like, shape (N, n, n)
        Closed-loop differential dynamics at each point.

    Returns
    -------
    ndarray, shape (N,)
        The rate at each point; ``−inf`` where ``M0`` or ``M1`` is not
        positive definite or an input is not finite (at that point only).
    """
    M0, M1, Phi = (np.asarray(v, dtype=float) for v in (M0, M1, Phi))
    N, n = M0.shape[0], M0.shape[1]
    out = np.full(N, -np.inf)
    if N == 0:
        return out
    with np.errstate(all="ignore"):
        ok = _finite(M0) & _finite(M1) & _finite(Phi)
        eye = np.eye(n)
        M0s = _sym(np.where(ok[:, None, None], M0, eye))
        M1s = _sym(np.where(ok[:, None, None], M1, eye))
        ok &= (np.linalg.eigvalsh(M0s)[:, 0] > 0) & (np.linalg.eigvalsh(M1s)[:, 0] > 0)
        if not np.any(ok):
            return out
        P = Phi[ok]
        Li = np.linalg.inv(np.linalg.cholesky(M0s[ok]))
        T = Li @ np.swapaxes(P, 1, 2) @ M1s[ok] @ P @ np.swapaxes(Li, 1, 2)
        out[ok] = 1.0 - np.linalg.eigvalsh(_sym(T))[:, -1]
    return out


def point_rates(M0, M1, A, B, K) -> np.ndarray:
    """``1 − λ_max(Φᵀ M1 Φ, M0)`` per point with ``Φ = A + B K``.

    Parameters
    ----------
    M0 : array_like, shape (N, n, n)
        Metric ``M(x)`` at the states.
    M1 : array_like, shape (N, n, n)
        Metric ``M(x+)`` at the successors.
    A : array_like, shape (N, n, n)
        State Jacobians ``∂x+/∂x``.
    B : array_like, shape (N, n, m)
        Input Jacobians ``∂x+/∂u``.
    K : array_like, shape (N, m, n)
        Differential gains at the states.

    Returns
    -------
    ndarray, shape (N,)
        The rate at each point; ``−inf`` where a metric is not positive
        definite or an input is not finite (at that point only).
    """
    A, B, K = (np.asarray(v, dtype=float) for v in (A, B, K))
    with np.errstate(all="ignore"):
        Phi = A + B @ K
    return closed_loop_rates(M0, M1, Phi)
