"""Geodesic under the metric ``M(x, r̂)`` and the control law integrated along it.

The curve ``γ(s)``, ``s ∈ [0, 1]``, joins the reference ``γ(0) = x*`` to the
current state ``γ(1) = x``. It is a polynomial of degree ``D`` written on the
Chebyshev basis in ``t = 2 s - 1``,

    γ(s) = Σ_{k=0..D} c_k T_k(t).

The two endpoint conditions fix ``c_0`` and ``c_1`` as linear functions of
``x*``, ``x`` and the interior coefficients ``c_2 … c_D``:

    c_0 = (x + x*)/2 - Σ_{k even ≥ 2} c_k,    c_1 = (x - x*)/2 - Σ_{k odd ≥ 3} c_k,

so that ``γ(s) = x* + s (x - x*) + Σ_{k≥2} c_k b_k(t)`` with ``b_k = T_k - 1``
(``k`` even) or ``b_k = T_k - t`` (``k`` odd), each vanishing at both ends. The
decision vector ``z = vec(c_2, …, c_D)`` (length ``n (D - 1)``) is therefore
unconstrained and ``z = 0`` is the straight line. The energy

    E(z) = ∫_0^1 γ'(s)ᵀ M(γ(s), r̂) γ'(s) ds

and the control

    u = u* + ∫_0^1 K(γ(s), r̂) γ'(s) ds

(the paper's eq. (adapt ctl int)) are evaluated by the same ``Q``-node
quadrature (Gauss–Legendre by default, Clenshaw–Curtis on request). The
Riemannian distance is ``d = sqrt(E)`` at the minimiser (for a geodesic,
which has constant speed, ``∫ sqrt(γ'ᵀMγ') ds = sqrt(E)``).

Choice of ``D`` and ``Q``, measured on the CSTR boxes (150 random
``(x, x*, r̂)``) with random tanh MLP metrics of the trained network's shape
(3 x 15 hidden units, ``M = 0.1 I + L Lᵀ``, eigenvalues from 0.1 to 2.2 over the
box), against a ``D = 12``, ``Q = 24`` reference; error of the control
``max |Δu|`` (median in brackets), for a median ``|u - u*|`` of 0.1–0.17:

======  ==================  ==================  ==================
D, Q    seed 1              seed 2              seed 3
======  ==================  ==================  ==================
3, 3    2.6e-3 (1.2e-6)     1.7e-3 (2.5e-7)     7.7e-4 (2.3e-7)
4, 4    1.6e-3 (4.3e-8)     2.7e-4 (3.5e-9)     8.2e-5 (5.7e-9)
4, 6    1.2e-3 (3.6e-8)     4.3e-5 (7.0e-10)    2.0e-5 (1.6e-9)
5, 5    1.1e-4 (1.0e-9)     4.1e-5 (6.4e-11)    2.4e-5 (1.6e-10)
======  ==================  ==================  ==================

The worst cases are the rare pairs far apart across the box; between ``x`` and
a nearby reference all choices agree to 1e-7. More nodes than ``D`` barely
help, so the default is ``D = 4`` with the fewest Gauss nodes that integrate a
constant metric exactly, ``Q = 4``: a control error below 1e-3 of the input
range, far below the closed loop's other errors (estimation, model mismatch),
at the lowest cost (the exported C controller's run time is proportional to
``Q``).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .curves import GeodesicSettings, curve_basis, quadrature_rule
from .errors import BuildError
from .model import Model
from .protocols import old_verb
from .solvers import SolverStats, ipopt_options

__all__ = [
    "GeodesicSettings",
    "GeodesicResult",
    "CurveEvaluation",
    "GeodesicController",
    "quadrature_rule",
    "curve_basis",
    "constant_metric",
    "random_mlp_metric",
]

@dataclass(frozen=True)
class CurveEvaluation:
    """Energy and integrated feedback of one given curve.

    Parameters
    ----------
    energy : float
        ``E = ∫ γ'ᵀ M(γ, r̂) γ' ds`` by the controller's quadrature.
    distance : float
        ``sqrt(E)`` (the Riemannian distance when the curve is the geodesic).
    du : numpy.ndarray, shape (m,)
        ``∫ K(γ, r̂) γ' ds``, so that ``u = u* + du`` before saturation.
    """

    energy: float
    distance: float
    du: np.ndarray


@dataclass(frozen=True)
class GeodesicResult:
    """Outcome of one control step.

    Parameters
    ----------
    u : numpy.ndarray, shape (m,)
        Control saturated to the input box.
    u_unsaturated : numpy.ndarray, shape (m,)
        ``u* + ∫ K γ' ds`` before saturation.
    saturated : bool
        Whether any component of ``u_unsaturated`` lay outside the input box.
    energy : float
        Energy of the curve used for the control.
    distance : float
        ``sqrt(energy)``, the Riemannian distance ``d(x, x*)`` when the solve succeeded.
    coefficients : numpy.ndarray, shape (n, D + 1)
        All Chebyshev coefficients ``c_0 … c_D`` (columns) of the curve used.
    interior : numpy.ndarray, shape (n (D - 1),)
        The decision vector ``z = vec(c_2, …, c_D)`` of the curve used.
    success : bool
        Whether the geodesic solve converged (``True`` also for ``x == x*``,
        solved exactly).
    iterations : int
        Solver iterations spent in this call (all attempts, Newton and IPOPT).
    fallback : bool
        Whether the straight line replaced a failed or non-finite geodesic.
    status : str
        The solver's status of the last attempt (``"x_equals_reference"`` when
        no solve was needed, ``"newton: converged"`` for the compiled kernel).
    outside_box : bool
        Whether ``x`` or ``x_ref`` lay outside the state box or ``r_hat``
        outside the parameter box, where the metric is not certified (the
        control is still computed, finite and saturated).
    seconds : float
        Wall time of the call.
    stats : SolverStats or None
        What the solver that produced the curve did (``solver`` is
        ``"newton"``, ``"ipopt"`` or ``"none"`` when no solve was needed).
    """

    u: np.ndarray
    u_unsaturated: np.ndarray
    saturated: bool
    energy: float
    distance: float
    coefficients: np.ndarray
    interior: np.ndarray
    success: bool
    iterations: int
    fallback: bool
    status: str
    outside_box: bool = False
    seconds: float = 0.0
    stats: SolverStats | None = None


def _full_coefficients(interior: np.ndarray, x: np.ndarray, x_ref: np.ndarray,
                       degree: int) -> np.ndarray:
    """All Chebyshev coefficients ``(n, D + 1)`` from the interior vector and the ends."""
    n = x.size
    C = np.zeros((n, degree + 1))
    C[:, 2:] = np.reshape(interior, (n, degree - 1), order="F")
    C[:, 0] = 0.5 * (x + x_ref) - C[:, 2::2].sum(axis=1)
    C[:, 1] = 0.5 * (x - x_ref) - C[:, 3::2].sum(axis=1)
    return C


def _call_metric(metric: ca.Function, x, r):
    out = metric(x, r)
    if not isinstance(out, (tuple, list)) or len(out) < 2:
        raise ValueError("metric must return (M, K)")
    return out[0], out[1]


class GeodesicController:
    """Geodesic solve (IPOPT, built once) and the control law along it.

    Parameters
    ----------
    model : Model
        The plant; gives ``n``, ``m``, ``l`` and the input box.
    metric : casadi.Function
        ``(x (n x 1), r (l x 1)) -> (M (n x n), K (m x n))`` with ``M ≻ 0``.
    settings : GeodesicSettings, optional
        Discretisation and solver options; defaults if omitted.

    Attributes
    ----------
    nodes, weights : numpy.ndarray, shape (Q,)
        Quadrature rule on ``[0, 1]``.
    basis, basis_derivative : numpy.ndarray, shape (D - 1, Q)
        ``b_k`` and ``d b_k / ds`` at the nodes (see :func:`curve_basis`).
    n_interior : int
        Length ``n (D - 1)`` of the decision vector ``z``.
    energy_function, energy_derivatives, control_function : casadi.Function
        ``(z, x, x_ref, r) -> E``, ``-> (E, ∇E, tril ∇²E)`` and ``-> (E, du)``:
        the exact expressions IPOPT solves.
    """

    def __init__(self, model: Model, metric: ca.Function, settings: GeodesicSettings | None = None):
        self.model = model
        self.metric = metric
        self.settings = settings if settings is not None else GeodesicSettings()
        n, m, l = model.n, model.m, model.l
        if metric.n_in() != 2 or metric.n_out() < 2:
            raise ValueError("metric must be a Function (x, r) -> (M, K)")
        if metric.size_in(0) != (n, 1) or metric.size_in(1) != (l, 1):
            raise ValueError(f"metric inputs must be ({n}, 1) and ({l}, 1), got "
                             f"{metric.size_in(0)} and {metric.size_in(1)}")
        if metric.size_out(0) != (n, n) or metric.size_out(1) != (m, n):
            raise ValueError(f"metric outputs must be ({n}, {n}) and ({m}, {n}), got "
                             f"{metric.size_out(0)} and {metric.size_out(1)}")
        D = self.settings.degree
        self.n_interior = n * (D - 1)
        s, w = quadrature_rule(self.settings.nodes, self.settings.quadrature)
        self.nodes, self.weights = s, w
        self.basis, self.basis_derivative = curve_basis(D, s)
        self._build_functions()
        self._build_solver()
        self._z_prev = np.zeros(self.n_interior)

    # ------------------------------------------------------------------ build
    def _symbolic(self, sym):
        n, l, D = self.model.n, self.model.l, self.settings.degree
        z, x, xr, r = (sym.sym("z", self.n_interior), sym.sym("x", n), sym.sym("x_ref", n),
                       sym.sym("r", l))
        Z = ca.reshape(z, n, D - 1)
        dx = x - xr
        energy, du = 0, 0
        for q in range(self.nodes.size):
            gamma = xr + self.nodes[q] * dx + ca.mtimes(Z, ca.DM(self.basis[:, q]))
            dgamma = dx + ca.mtimes(Z, ca.DM(self.basis_derivative[:, q]))
            M, K = _call_metric(self.metric, gamma, r)
            energy = energy + self.weights[q] * ca.dot(dgamma, ca.mtimes(M, dgamma))
            du = du + self.weights[q] * ca.mtimes(K, dgamma)
        return z, x, xr, r, energy, du

    def _build_functions(self):
        try:
            z, x, xr, r, energy, du = self._symbolic(ca.SX)
        except Exception:  # metric not evaluable on SX (e.g. calls an external): use MX
            z, x, xr, r, energy, du = self._symbolic(ca.MX)
        self._sym = (z, x, xr, r, energy)
        args, names = [z, x, xr, r], ["z", "x", "x_ref", "r"]
        hess, grad = ca.hessian(energy, z)
        self.energy_function = ca.Function("geodesic_energy", args, [energy], names, ["E"])
        self.energy_derivatives = ca.Function(
            "geodesic_energy_derivatives", args,
            [energy, ca.densify(grad), ca.densify(ca.tril(hess))], names, ["E", "g", "H"])
        self.control_function = ca.Function(
            "geodesic_control", args, [energy, ca.densify(du)], names, ["E", "du"])

    def _build_solver(self):
        z, x, xr, r, energy = self._sym
        st = self.settings
        opts = ipopt_options(tol=st.tol, max_iter=st.max_iter, extra=st.ipopt_options,
                             error_on_fail=False)
        nlp = {"x": z, "p": ca.vertcat(x, xr, r), "f": energy}
        self._solver = ca.nlpsol("geodesic", "ipopt", nlp, opts)
        self._fast = None
        self.fast_error = None
        if st.solver == "newton":
            self._build_fast()

    def _build_fast(self):
        """Export and compile the damped-Newton C kernel (IPOPT stays the fallback)."""
        from .codegen.wrapper import CClosedLoopController  # codegen imports this module

        try:
            self._fast = CClosedLoopController.build(self.model, self.metric, self.settings)
        except (BuildError, OSError, RuntimeError) as exc:
            self.fast_error = str(exc)
            warnings.warn(f"geodesic: the compiled Newton kernel is not available ({exc}); "
                          "every geodesic is solved by IPOPT", RuntimeWarning, stacklevel=3)

    # ------------------------------------------------------------------- use
    def reset(self) -> None:
        """Forget the warm start (the next solve starts from the straight line)."""
        self._z_prev = np.zeros(self.n_interior)

    def evaluate_curve(self, interior, x, x_ref, r_hat) -> CurveEvaluation:
        """Energy, distance and integrated feedback of a given curve.

        Parameters
        ----------
        interior : array_like, shape (n (D - 1),) or (n, D + 1)
            The interior vector ``z`` or all Chebyshev coefficients (of which
            columns ``2 … D`` are used; the ends are always ``x*`` and ``x``).
        x : array_like, shape (n,)
            Current state ``γ(1)``.
        x_ref : array_like, shape (n,)
            Reference state ``γ(0)``.
        r_hat : array_like, shape (l,)
            Parameter estimate at which ``M`` and ``K`` are evaluated.

        Returns
        -------
        CurveEvaluation
            Energy, ``sqrt`` of it and ``∫ K γ' ds``.
        """
        z = np.asarray(interior, dtype=float)
        if z.ndim == 2:
            z = z[:, 2:].reshape(-1, order="F")
        E, du = self.control_function(z, _vec(x), _vec(x_ref), _vec(r_hat))
        E = float(E)
        return CurveEvaluation(energy=E, distance=float(np.sqrt(max(E, 0.0))),
                               du=np.asarray(du, dtype=float).reshape(-1))

    def straight_line(self, x, x_ref, r_hat) -> CurveEvaluation:
        """:meth:`evaluate_curve` for the straight line ``γ(s) = x* + s (x - x*)``.

        Parameters
        ----------
        x : array_like, shape (n,)
            Current state.
        x_ref : array_like, shape (n,)
            Reference state.
        r_hat : array_like, shape (l,)
            Parameter estimate.

        Returns
        -------
        CurveEvaluation
            Energy and integrated feedback of the straight line.
        """
        return self.evaluate_curve(np.zeros(self.n_interior), x, x_ref, r_hat)

    def step(self, x, x_ref, u_ref, r_hat) -> GeodesicResult:
        """Solve the geodesic from ``x*`` to ``x`` and return the saturated control.

        With ``solver="newton"`` the compiled kernel solves first (from the
        straight line) and IPOPT only when it does not converge.

        Parameters
        ----------
        x : array_like, shape (n,)
            Current state.
        x_ref : array_like, shape (n,)
            Reference state ``x*``.
        u_ref : array_like, shape (m,)
            Reference input ``u*``.
        r_hat : array_like, shape (l,)
            Current parameter estimate ``r̂``.

        Returns
        -------
        GeodesicResult
            The control and the geodesic behind it.

        Raises
        ------
        ValueError
            If an input has the wrong size or a non-finite entry.
        """
        start = time.perf_counter()
        n, m, l = self.model.n, self.model.m, self.model.l
        x, x_ref, u_ref, r_hat = _vec(x), _vec(x_ref), _vec(u_ref), _vec(r_hat)
        if (x.size, x_ref.size, u_ref.size, r_hat.size) != (n, n, m, l) \
                or not np.isfinite(np.concatenate([x, x_ref, u_ref, r_hat])).all():
            _check_inputs(x, x_ref, u_ref, r_hat, (n, n, m, l))
        zero = np.zeros(self.n_interior)
        if np.array_equal(x, x_ref):
            stats = SolverStats("none", True, "x_equals_reference", 0,
                                time.perf_counter() - start)
            return self._result(zero, x, x_ref, u_ref, r_hat, True, False, stats, start)
        newton_iterations, failed = 0, ""
        if self._fast is not None:
            fast = self._fast.controller.control(x, x_ref, u_ref, r_hat)
            newton_iterations = max(fast.newton_steps, 0)
            if fast.solve_code == 0 and np.all(np.isfinite(fast.interior)):
                self._z_prev = fast.interior.copy()
                return self._fast_result(fast, x, x_ref, u_ref, r_hat, start)
            failed = f"newton: return code {fast.code}; "
        line = self.straight_line(x, x_ref, r_hat)
        starts = [self._z_prev, zero] if self.settings.warm_start else [zero]
        if np.array_equal(starts[0], zero):
            starts = [zero]
        iterations, status = newton_iterations, ""
        for z0 in starts:
            sol = self._solver(x0=z0, p=np.concatenate([x, x_ref, r_hat]))
            attempt = SolverStats.from_casadi(self._solver.stats())
            iterations += attempt.iterations
            status = attempt.status
            z = np.asarray(sol["x"], dtype=float).reshape(-1)
            energy = float(sol["f"])
            good = attempt.success and np.all(np.isfinite(z)) and np.isfinite(energy)
            # a warm start may land in a worse local minimum than the straight line
            if good and energy <= line.energy + 1e-12 * (1.0 + abs(line.energy)):
                self._z_prev = z
                record = SolverStats("ipopt", True, failed + status, iterations,
                                     time.perf_counter() - start)
                return self._result(z, x, x_ref, u_ref, r_hat, True, False, record, start)
        self._z_prev = zero
        record = SolverStats("ipopt", False, failed + status, iterations,
                             time.perf_counter() - start)
        return self._result(zero, x, x_ref, u_ref, r_hat, False, True, record, start)

    control = old_verb(step, "control")

    def _fast_result(self, fast, x, x_ref, u_ref, r_hat, start):
        """A :class:`GeodesicResult` of a converged compiled Newton solve."""
        z, u_raw = fast.interior, fast.u_unsaturated  # fresh copies from the wrapper
        box = self.model.input_box
        seconds = time.perf_counter() - start
        return GeodesicResult(
            u=fast.u, u_unsaturated=u_raw,
            saturated=bool((u_raw < box[:, 0]).any() or (u_raw > box[:, 1]).any()),
            energy=fast.energy, distance=float(np.sqrt(max(fast.energy, 0.0))),
            coefficients=_full_coefficients(z, x, x_ref, self.settings.degree), interior=z,
            success=True, iterations=int(fast.newton_steps), fallback=False,
            status="newton: converged", outside_box=fast.outside_box, seconds=seconds,
            stats=SolverStats("newton", True, "converged", int(fast.newton_steps), seconds))

    def _result(self, z, x, x_ref, u_ref, r_hat, success, fallback, stats, start):
        ev = self.evaluate_curve(z, x, x_ref, r_hat)
        u_raw = u_ref + ev.du
        u = self.model.clip_input(u_raw)
        if not np.all(np.isfinite(u_raw)):  # cannot happen for a finite metric; stay finite
            u = self.model.clip_input(u_ref)
            fallback = True
        box = self.model.input_box
        saturated = bool(np.any(u_raw < box[:, 0]) or np.any(u_raw > box[:, 1]))
        outside = not (self.model.contains_state(x) and self.model.contains_state(x_ref)
                       and self.model.contains_parameter(r_hat))
        return GeodesicResult(
            u=u, u_unsaturated=u_raw, saturated=saturated, energy=ev.energy,
            distance=ev.distance,
            coefficients=_full_coefficients(z, x, x_ref, self.settings.degree),
            interior=np.array(z, dtype=float), success=success, iterations=stats.iterations,
            fallback=fallback, status=stats.status, outside_box=outside,
            seconds=time.perf_counter() - start, stats=stats)


def _vec(v) -> np.ndarray:
    return np.asarray(v, dtype=float).reshape(-1)


def _check_inputs(x, x_ref, u_ref, r_hat, sizes):
    """Raise the ValueError that names the first input of a wrong size or not finite."""
    for name, v, size in zip(("x", "x_ref", "u_ref", "r_hat"), (x, x_ref, u_ref, r_hat),
                             sizes, strict=True):
        if v.size != size:
            raise ValueError(f"{name} has {v.size} entries, expected {size}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} has a non-finite entry: {v.tolist()}")


def constant_metric(M, K, l: int = 1) -> ca.Function:
    """A metric Function with constant ``M`` and ``K``, of the package's signature.

    Parameters
    ----------
    M : array_like, shape (n, n)
        Symmetric positive definite metric.
    K : array_like, shape (m, n)
        Differential feedback gain.
    l : int
        Number of parameters ``r`` the Function accepts (and ignores).

    Returns
    -------
    casadi.Function
        ``(x (n x 1), r (l x 1)) -> (M, K)``.
    """
    M, K = np.asarray(M, dtype=float), np.asarray(K, dtype=float)
    x, r = ca.SX.sym("x", M.shape[0]), ca.SX.sym("r", l)
    return ca.Function("metric", [x, r], [ca.SX(ca.DM(M)), ca.SX(ca.DM(K))],
                       ["x", "r"], ["M", "K"])


def random_mlp_metric(n: int, m: int, l: int, hidden=(15, 15, 15), seed: int = 0,
                      weight_scale: float = 1.0, eps: float = 0.1,
                      k_offset=None) -> ca.Function:
    """A random tanh MLP metric shaped like the trained one (for tests and benchmarks).

    The network maps ``(x, r)`` through ``tanh`` hidden layers to the entries of
    a lower-triangular ``L`` and of ``K``; ``M = eps I + L Lᵀ``.

    Parameters
    ----------
    n : int
        Number of states.
    m : int
        Number of inputs.
    l : int
        Number of parameters.
    hidden : sequence of int
        Hidden layer widths.
    seed : int
        Seed of the weights.
    weight_scale : float
        Weights are ``N(0, weight_scale² / fan_in)``.
    eps : float
        Lower bound ``eps I`` added to ``L Lᵀ``.
    k_offset : array_like, shape (m, n), optional
        Constant added to the network's ``K`` (e.g. a stabilising gain).

    Returns
    -------
    casadi.Function
        ``(x (n x 1), r (l x 1)) -> (M (n x n), K (m x n))``.
    """
    rng = np.random.default_rng(seed)
    x, r = ca.SX.sym("x", n), ca.SX.sym("r", l)
    h = ca.vertcat(x, r)
    n_tri = n * (n + 1) // 2
    widths = [n + l, *hidden, n_tri + m * n]
    for i in range(len(widths) - 1):
        W = rng.normal(0.0, weight_scale / np.sqrt(widths[i]), (widths[i + 1], widths[i]))
        b = rng.normal(0.0, 0.1, widths[i + 1])
        h = ca.mtimes(ca.DM(W), h) + ca.DM(b)
        if i < len(widths) - 2:
            h = ca.tanh(h)
    L = ca.SX.zeros(n, n)
    idx = 0
    for i in range(n):
        for j in range(i + 1):
            L[i, j] = h[idx]
            idx += 1
    M = eps * ca.SX.eye(n) + ca.mtimes(L, L.T)
    K = ca.reshape(h[n_tri:], m, n)
    if k_offset is not None:
        K = K + ca.DM(np.asarray(k_offset, dtype=float).reshape(m, n))
    return ca.Function("metric", [x, r], [M, K], ["x", "r"], ["M", "K"])
