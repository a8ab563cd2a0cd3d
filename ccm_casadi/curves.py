"""Settings of the geodesic and the curve it is sought in (shared by the Python and C paths).

The geodesic is a curve ``γ(s)``, ``s ∈ [0, 1]``, from ``x*`` to ``x`` written
in a Chebyshev basis (:func:`curve_basis`) whose energy is integrated by a
quadrature rule (:func:`quadrature_rule`); :class:`GeodesicSettings` chooses
both and the solver. :mod:`ccm_casadi.geodesic` solves it in Python and
:mod:`ccm_casadi.codegen` exports the same curve as C; both import this
module, which imports neither.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.polynomial import chebyshev as cheb

from .errors import ConfigError
from .values import is_integral, is_real

__all__ = ["GeodesicSettings", "quadrature_rule", "curve_basis"]

_QUADRATURES = ("gauss-legendre", "clenshaw-curtis")
_SOLVERS = ("ipopt", "newton")


@dataclass(frozen=True)
class GeodesicSettings:
    """Discretisation of the geodesic and options of its IPOPT solve.

    Parameters
    ----------
    degree : int
        Degree ``D`` of the Chebyshev polynomial curve (``D ≥ 2``; ``D - 1``
        interior coefficient vectors are optimised).
    nodes : int
        Number ``Q`` of quadrature nodes. Gauss–Legendre needs ``Q ≥ D`` and
        Clenshaw–Curtis ``Q ≥ 2 D - 1`` so that a constant metric's energy is
        integrated exactly (and the energy's Hessian is positive definite).
    quadrature : str
        ``"gauss-legendre"`` or ``"clenshaw-curtis"``.
    tol : float
        IPOPT's ``tol`` (on the energy's gradient, the problem being unconstrained).
        The ``"newton"`` kernel has its own tolerances (``ExportSettings``).
    max_iter : int
        IPOPT's ``max_iter``. ``0`` makes every IPOPT solve stop at iteration 0,
        which forces the straight-line fallback (used by the tests); the
        ``"newton"`` kernel, which caps its own steps, does not read it.
    warm_start : bool
        Start each solve from the previous call's interior coefficients (else
        from the straight line).
    ipopt_options : dict
        Further IPOPT options (without the ``ipopt.`` prefix), applied last.
    solver : str
        ``"ipopt"`` (default): every geodesic is solved by IPOPT. ``"newton"``:
        by the compiled damped-Newton C kernel of :mod:`ccm_casadi.codegen`
        (exported and compiled once, when the controller is built; needs a C
        compiler), with IPOPT as the fallback whenever the kernel does not
        converge; without a compiler every solve uses IPOPT (one warning).
    """

    degree: int = 4
    nodes: int = 4
    quadrature: str = "gauss-legendre"
    tol: float = 1e-12
    max_iter: int = 100
    warm_start: bool = True
    ipopt_options: dict = field(default_factory=dict)
    solver: str = "ipopt"

    def __post_init__(self):
        if not is_integral(self.degree) or self.degree < 2:
            raise ConfigError(f"GeodesicSettings.degree must be an integer >= 2, got "
                              f"{self.degree!r}")
        if self.quadrature not in _QUADRATURES:
            raise ConfigError(f"GeodesicSettings.quadrature must be one of {_QUADRATURES}, "
                              f"got {self.quadrature!r}")
        needed = self.degree if self.quadrature == "gauss-legendre" else 2 * self.degree - 1
        if not is_integral(self.nodes) or self.nodes < needed:
            raise ConfigError(f"GeodesicSettings: {self.quadrature} with degree {self.degree} "
                              f"needs at least {needed} nodes, got {self.nodes!r}")
        if not (is_real(self.tol) and self.tol > 0):
            raise ConfigError(f"GeodesicSettings.tol must be a positive number, got "
                              f"{self.tol!r}")
        if not is_integral(self.max_iter) or self.max_iter < 0:
            raise ConfigError(f"GeodesicSettings.max_iter must be a non-negative integer, got "
                              f"{self.max_iter!r}")
        if not isinstance(self.warm_start, (bool, np.bool_)):
            raise ConfigError(f"GeodesicSettings.warm_start must be True or False, got "
                              f"{self.warm_start!r}")
        if not isinstance(self.ipopt_options, dict):
            raise ConfigError("GeodesicSettings.ipopt_options must be a dict, got "
                              f"{type(self.ipopt_options).__name__}")
        if self.solver not in _SOLVERS:
            raise ConfigError(f"GeodesicSettings.solver must be one of {_SOLVERS}, got "
                              f"{self.solver!r}")


def quadrature_rule(nodes: int, kind: str = "gauss-legendre") -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights of a quadrature rule on ``s ∈ [0, 1]``.

    Parameters
    ----------
    nodes : int
        Number of nodes ``Q`` (``Q ≥ 2`` for Clenshaw–Curtis).
    kind : str
        ``"gauss-legendre"`` or ``"clenshaw-curtis"``.

    Returns
    -------
    s : numpy.ndarray, shape (Q,)
        Nodes in increasing order.
    w : numpy.ndarray, shape (Q,)
        Weights, summing to one.
    """
    if kind == "gauss-legendre":
        t, w = np.polynomial.legendre.leggauss(nodes)
    elif kind == "clenshaw-curtis":
        t, w = _clenshaw_curtis(nodes)
    else:
        raise ValueError(f"unknown quadrature {kind!r}")
    return (t + 1.0) / 2.0, w / 2.0


def _clenshaw_curtis(nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Clenshaw–Curtis nodes and weights on ``[-1, 1]`` (Trefethen's ``clencurt``)."""
    if nodes < 2:
        raise ValueError("Clenshaw-Curtis needs at least 2 nodes")
    N = nodes - 1
    theta = np.pi * np.arange(N + 1) / N
    t = -np.cos(theta)
    w = np.zeros(N + 1)
    v = np.ones(N - 1)
    inner = theta[1:-1]
    if N % 2 == 0:
        w[0] = w[N] = 1.0 / (N ** 2 - 1)
        for k in range(1, N // 2):
            v -= 2.0 * np.cos(2 * k * inner) / (4 * k ** 2 - 1)
        v -= np.cos(N * inner) / (N ** 2 - 1)
    else:
        w[0] = w[N] = 1.0 / N ** 2
        for k in range(1, (N - 1) // 2 + 1):
            v -= 2.0 * np.cos(2 * k * inner) / (4 * k ** 2 - 1)
    w[1:-1] = 2.0 * v / N
    return t, w


def curve_basis(degree: int, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Values and ``s``-derivatives of the endpoint-free basis ``b_2 … b_D`` at ``s``.

    Parameters
    ----------
    degree : int
        Polynomial degree ``D ≥ 2``.
    s : numpy.ndarray, shape (Q,)
        Points in ``[0, 1]``.

    Returns
    -------
    B : numpy.ndarray, shape (D - 1, Q)
        ``B[k - 2, q] = b_k(2 s_q - 1)``.
    dB : numpy.ndarray, shape (D - 1, Q)
        ``dB[k - 2, q] = d b_k / ds`` at ``s_q`` (that is ``2 b_k'(t)``).
    """
    t = 2.0 * np.asarray(s, dtype=float) - 1.0
    B = np.zeros((degree - 1, t.size))
    dB = np.zeros((degree - 1, t.size))
    for k in range(2, degree + 1):
        coef = np.zeros(k + 1)
        coef[k] = 1.0
        if k % 2 == 0:
            coef[0] -= 1.0
        else:
            coef[1] -= 1.0
        B[k - 2] = cheb.chebval(t, coef)
        dB[k - 2] = 2.0 * cheb.chebval(t, cheb.chebder(coef))
    return B, dB
