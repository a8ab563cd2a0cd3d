"""Model-feasible equilibrium references for a setpoint and a parameter estimate.

For a setpoint ``x_sp`` and the current estimate ``r̂`` the reference generator
finds the equilibrium ``(x*, u*)`` of the *estimated* plant (the paper's
eq. (pro unc ref) with ``x*_{k+1} = x*_k``)

    x* = f(r̂, x*) + g(r̂, x*) u*,    x* ∈ 𝒳,  u* ∈ 𝒰,

closest to the setpoint in the weighted sense ``Σ_i w_i (x*_i − x_sp,i)²``.
A state with weight 0 "follows": only the states with a positive weight are
held near the setpoint, the others (and the input) take whatever value the
equilibrium requires. For the CSTR with weights ``[0, 1]`` the temperature is
held and the concentration follows.

The answer is only a feasible trajectory of the true plant when ``r̂ = r``; with
a wrong estimate it is the wrong equilibrium, which is the tracking offset the
paper removes by estimating ``r`` online.

One IPOPT ``nlpsol`` is built per generator; every call only changes the
parameter values (setpoint and estimate) and the initial guess, which is the
last feasible solution. IPOPT's answer is polished by Newton steps on the
equilibrium equation so that ``max |x* − f − g u*|`` is at round-off level.

With ``ReferenceSettings(solver="newton")`` a warm-started call first runs
Newton's method on the KKT conditions of the same problem from the last
solution and its multipliers (:func:`ccm_casadi.newton.kkt_newton`, one CasADi
Function for the gradient, the equation, its Jacobian and the Lagrangian's
Hessian), and accepts the answer only when it lies strictly inside the boxes
and is a strict local minimiser; otherwise (a bound may be active, the first
call, a failure) IPOPT solves as above.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .errors import ConfigError
from .model import Model
from .newton import kkt_newton
from .protocols import old_verb
from .solvers import BufferedCall, SolverStats, ipopt_options
from .values import is_integral, is_real

__all__ = ["ReferenceSettings", "ReferenceResult", "FeasibilityReport",
           "ReferenceGenerator", "check_feasible"]


@dataclass(frozen=True)
class ReferenceSettings:
    """Settings of the reference generator.

    Parameters
    ----------
    residual_tolerance : float
        A reference is accepted only if ``max |x* − f(r̂, x*) − g(r̂, x*) u*|``
        is below this value (after polishing).
    newton_steps : int
        Maximum number of Newton steps on the equilibrium equation after IPOPT.
        Variables at a bound are kept fixed; the step is the minimum-norm one.
    bound_margin : float
        A variable closer than this to a bound counts as "at the bound" and is
        not moved by the Newton polish.
    max_iter : int
        IPOPT ``max_iter`` of one solve.
    tol : float
        IPOPT ``tol``.
    constr_viol_tol : float
        IPOPT ``constr_viol_tol``.
    print_level : int
        IPOPT ``print_level`` (0 is silent).
    retry_cold : bool
        If the warm-started solve fails, retry from the (clipped) setpoint and
        from the box centre before reporting failure.
    ipopt_options : dict
        Further IPOPT options (names without the ``ipopt.`` prefix); they
        override the ones above.
    solver : str
        ``"ipopt"`` (default) or ``"newton"``: Newton's method on the KKT
        conditions from the warm start first, IPOPT when it fails or a bound
        may be active (see the module docstring).

    Raises
    ------
    ConfigError
        If a value is out of range.
    """

    residual_tolerance: float = 1e-10
    newton_steps: int = 3
    bound_margin: float = 1e-8
    max_iter: int = 200
    tol: float = 1e-12
    constr_viol_tol: float = 1e-12
    print_level: int = 0
    retry_cold: bool = True
    ipopt_options: dict = field(default_factory=dict)
    solver: str = "ipopt"

    def __post_init__(self):
        def bad(name, expected):
            raise ConfigError(f"ReferenceSettings.{name} must be {expected}, got "
                              f"{getattr(self, name)!r}")

        for name in ("residual_tolerance", "tol", "constr_viol_tol"):
            if not (is_real(getattr(self, name)) and getattr(self, name) > 0):
                bad(name, "a positive number")
        if not (is_real(self.bound_margin) and self.bound_margin >= 0):
            bad("bound_margin", "a number >= 0")
        for name in ("newton_steps", "max_iter"):
            if not (is_integral(getattr(self, name)) and getattr(self, name) >= 0):
                bad(name, "a non-negative integer")
        if not (is_integral(self.print_level) and 0 <= self.print_level <= 12):
            bad("print_level", "an integer in [0, 12]")
        if not isinstance(self.retry_cold, (bool, np.bool_)):
            bad("retry_cold", "True or False")
        if not isinstance(self.ipopt_options, dict):
            bad("ipopt_options", "a dict")
        if self.solver not in ("ipopt", "newton"):
            bad("solver", "'ipopt' or 'newton'")


@dataclass
class ReferenceResult:
    """Outcome of one reference computation.

    Parameters
    ----------
    x_ref : ndarray, shape (n,)
        Equilibrium state ``x*`` (NaN when ``success`` is false).
    u_ref : ndarray, shape (m,)
        Equilibrium input ``u*`` (NaN when ``success`` is false).
    success : bool
        Whether a feasible equilibrium within the boxes was found.
    residual : float
        ``max |x* − f(r̂, x*) − g(r̂, x*) u*|`` of the returned point (of the
        best point tried when ``success`` is false; inf if none was evaluated).
    status : str
        Human-readable status (the solver's return status, reason of a failure).
    distance : float
        Weighted distance ``sqrt(Σ w_i (x*_i − x_sp,i)²)`` (NaN on failure).
    iterations : int
        Solver iterations summed over the attempts.
    seconds : float
        Wall time of the call.
    stats : SolverStats or None
        What the solvers did, over all attempts (None when none was called).
    multipliers : ndarray or None
        Multipliers of the equilibrium equation at ``(x*, u*)`` (the warm
        start of the next Newton solve).
    outside_box : bool
        Whether a successful reference was computed for an estimate ``r̂``
        outside the parameter box ℛ, where no pair is trained or certified
        (the equilibrium is the model's, extrapolated).
    """

    x_ref: np.ndarray
    u_ref: np.ndarray
    success: bool
    residual: float
    status: str
    distance: float = float("nan")
    iterations: int = 0
    seconds: float = 0.0
    stats: SolverStats | None = None
    multipliers: np.ndarray | None = None
    outside_box: bool = False

    @property
    def message(self) -> str:
        """The same as :attr:`status` (the field's name before the protocols)."""
        return self.status


@dataclass
class FeasibilityReport:
    """Whether a setpoint has a feasible equilibrium for an estimate.

    Parameters
    ----------
    feasible : bool
        True when an equilibrium within the boxes exists (and, if a held
        tolerance was asked for, reaches the held states within it).
    message : str
        Reason when not feasible; a short summary otherwise.
    result : ReferenceResult
        The reference computed for the check.
    held_error : float
        Largest ``|x*_i − x_sp,i|`` over the held states (weight > 0); NaN when
        no equilibrium was found.
    """

    feasible: bool
    message: str
    result: ReferenceResult
    held_error: float = float("nan")


class ReferenceGenerator:
    """Closest model-feasible equilibrium to a setpoint, for a parameter estimate.

    Parameters
    ----------
    model : Model
        The plant model (its state and input boxes bound the equilibrium).
    weights : array_like, shape (n,), optional
        Non-negative weight of each state in ``Σ w_i (x*_i − x_sp,i)²``; a zero
        weight lets that state follow. Default: all ones. At least one weight
        must be positive.
    settings : ReferenceSettings, optional
        Solver settings; default ``ReferenceSettings()``.

    Raises
    ------
    ConfigError
        If the weights have the wrong length, are negative or non-finite, or
        are all zero.
    """

    def __init__(self, model: Model, weights=None, settings: ReferenceSettings | None = None):
        self.model = model
        self.settings = settings if settings is not None else ReferenceSettings()
        n, m, l = model.n, model.m, model.l
        w = np.ones(n) if weights is None else np.asarray(weights, dtype=float).reshape(-1)
        if w.shape != (n,):
            raise ConfigError(f"reference weights have {w.size} entries, expected {n}")
        if not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
            raise ConfigError("reference weights must be finite, non-negative and not all "
                                f"zero, got {w.tolist()}")
        self.weights = w
        self._held = w > 0

        x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
        x_sp, r = ca.SX.sym("x_sp", n), ca.SX.sym("r", l)
        z = ca.vertcat(x, u)
        x_next = model.step(x, u, r)
        equation = x_next - x
        dev = x - x_sp
        objective = ca.sum1(ca.DM(w) * dev * dev)
        st = self.settings
        options = ipopt_options(tol=st.tol, max_iter=st.max_iter, print_level=st.print_level,
                                extra={"constr_viol_tol": st.constr_viol_tol,
                                       **st.ipopt_options}, error_on_fail=False)
        self._solver = ca.nlpsol("reference", "ipopt",
                                 {"x": z, "p": ca.vertcat(x_sp, r), "f": objective,
                                  "g": equation}, options)
        self._equation = ca.Function("equilibrium", [z, r],
                                     [equation, ca.jacobian(equation, z)])
        self._kkt = None
        if st.solver == "newton":
            # one packed input (z, lam, x_sp, r) and one packed output (f, ∇f, c, J, H):
            # a CasADi call from Python costs a conversion per argument
            lam = ca.SX.sym("lam", n)
            hess = ca.hessian(objective + ca.dot(lam, equation), z)[0]
            packed = ca.vertcat(objective, ca.gradient(objective, z), equation,
                                ca.vec(ca.jacobian(equation, z)), ca.vec(hess))
            self._kkt = BufferedCall(ca.Function("reference_kkt",
                                                 [ca.vertcat(z, lam, x_sp, r)],
                                                 [ca.densify(packed)]))
        self._lbz = np.concatenate([model.state_box[:, 0], model.input_box[:, 0]])
        self._ubz = np.concatenate([model.state_box[:, 1], model.input_box[:, 1]])
        self._zeros = np.zeros(n)
        self._last: ReferenceResult | None = None

    @property
    def last_feasible(self) -> ReferenceResult | None:
        """The last successful result of :meth:`step` (None before the first)."""
        return self._last

    def reset(self) -> None:
        """Forget the warm start (the next call starts from the setpoint)."""
        self._last = None

    def step(self, x_sp, estimate) -> ReferenceResult:
        """Reference for a setpoint and an estimate, warm-started from the last one.

        Never raises for numerical reasons: an infeasible setpoint, a solver
        failure or non-finite / wrongly sized input gives ``success=False``
        with a message, and the warm start is kept. An estimate outside the
        parameter box is solved for and flagged (``outside_box``).

        Parameters
        ----------
        x_sp : array_like, shape (n,)
            Setpoint of the state.
        estimate : array_like, shape (l,)
            Parameter estimate ``r̂``.

        Returns
        -------
        ReferenceResult
            The equilibrium and its status.
        """
        result = self._compute(x_sp, estimate, self._last)
        if result.success:
            self._last = result
        return result

    solve = old_verb(step, "solve")

    def check_feasible(self, x_sp, estimate, held_tolerance: float | None = None
                       ) -> FeasibilityReport:
        """Whether ``x_sp`` has a feasible equilibrium for ``estimate`` (cold start).

        Does not touch the warm start of :meth:`solve`; usable by scenario
        validation before a run.

        Parameters
        ----------
        x_sp : array_like, shape (n,)
            Setpoint of the state.
        estimate : array_like, shape (l,)
            Parameter estimate ``r̂``.
        held_tolerance : float, optional
            If given, the setpoint counts as feasible only when every held
            state (weight > 0) of the equilibrium is within this absolute
            distance of the setpoint; otherwise any equilibrium within the
            boxes will do.

        Returns
        -------
        FeasibilityReport
            Verdict, reason and the computed reference.
        """
        result = self._compute(x_sp, estimate, None)
        if not result.success:
            return FeasibilityReport(False, "setpoint has no feasible equilibrium for this "
                                     f"estimate: {result.message}", result)
        sp = np.asarray(x_sp, dtype=float).reshape(-1)
        held_error = float(np.max(np.abs(result.x_ref - sp)[self._held]))
        if held_tolerance is not None and held_error > held_tolerance:
            names = [nm for nm, h in zip(self.model.state_names, self._held, strict=True) if h]
            return FeasibilityReport(
                False, f"the closest equilibrium misses the held states {names} by "
                f"{held_error:.3g} > {held_tolerance:.3g}", result, held_error)
        return FeasibilityReport(True, f"feasible equilibrium, held-state error "
                                 f"{held_error:.3g}", result, held_error)

    # ------------------------------------------------------------------ internals

    def _failure(self, message, residual=float("inf"), iterations=0, start=None, stats=None):
        seconds = 0.0 if start is None else time.perf_counter() - start
        return ReferenceResult(np.full(self.model.n, np.nan), np.full(self.model.m, np.nan),
                               False, float(residual), message, float("nan"), iterations,
                               seconds, stats)

    def _accept(self, z, sp, residual, status, stats, multipliers, start):
        n = self.model.n
        x_ref, u_ref = z[:n], z[n:]
        distance = float(np.sqrt(np.sum(self.weights * (x_ref - sp) ** 2)))
        return ReferenceResult(x_ref, u_ref, True, residual, status, distance, stats.iterations,
                               time.perf_counter() - start, stats, multipliers)

    def _newton(self, sp, r, warm, start):
        """The KKT Newton solve from ``warm`` (``(result or None, iterations, status)``)."""
        k, q = self.model.n + self.model.m, self.model.n
        z0 = np.concatenate([warm.x_ref, warm.u_ref])
        fixed = np.concatenate([sp, r])
        cuts = np.cumsum([1, k, q, q * k])
        last = {}

        def kkt(z, lam):
            out = self._kkt(np.concatenate([z, lam, fixed]))
            f, grad, c, J, H = np.split(out, cuts)
            last["c"] = c
            return f[0], grad, c, J.reshape(q, k, order="F"), H.reshape(k, k, order="F")

        res = kkt_newton(kkt, z0, warm.multipliers, self._lbz, self._ubz,
                         bound_margin=max(self.settings.bound_margin, 1e-12))
        if not res.success:
            return None, res.iterations, f"newton: {res.status}; "
        residual = float(np.max(np.abs(last["c"])))  # c at the returned point
        if not residual < self.settings.residual_tolerance:
            return None, res.iterations, f"newton: equilibrium residual {residual:.3g}; "
        stats = SolverStats("newton", True, "converged", res.iterations,
                            time.perf_counter() - start)
        return (self._accept(res.x, sp, residual, "newton: converged", stats, res.multipliers,
                             start), res.iterations, "")

    def _compute(self, x_sp, estimate, warm) -> ReferenceResult:
        result = self._solve(x_sp, estimate, warm)
        result.outside_box = result.success and not self.model.contains_parameter(estimate)
        return result

    def _solve(self, x_sp, estimate, warm) -> ReferenceResult:
        start = time.perf_counter()
        n, l = self.model.n, self.model.l
        sp = np.asarray(x_sp, dtype=float).reshape(-1)
        r = np.asarray(estimate, dtype=float).reshape(-1)
        if sp.shape != (n,) or r.shape != (l,):
            return self._failure(f"setpoint has {sp.size} entries (expected {n}) and estimate "
                                 f"{r.size} (expected {l})", start=start)
        if not (np.all(np.isfinite(sp)) and np.all(np.isfinite(r))):
            return self._failure("setpoint or estimate is not finite", start=start)
        iterations, tried = 0, ""
        if self._kkt is not None and warm is not None and warm.multipliers is not None:
            result, iterations, tried = self._newton(sp, r, warm, start)
            if result is not None:
                return result
        guesses = [] if warm is None else [np.concatenate([warm.x_ref, warm.u_ref])]
        if warm is None or self.settings.retry_cold:
            centre = 0.5 * (self._lbz + self._ubz)
            from_sp = centre.copy()
            from_sp[:n] = np.clip(sp, self._lbz[:n], self._ubz[:n])
            guesses += [from_sp, centre]
        p = np.concatenate([sp, r])
        best_residual, messages = float("inf"), [tried.rstrip("; ")] if tried else []
        for guess in guesses:
            try:
                sol = self._solver(x0=guess, p=p, lbx=self._lbz, ubx=self._ubz,
                                   lbg=self._zeros, ubg=self._zeros)
                stats = self._solver.stats()
            except Exception as exc:  # CasADi evaluation error: report, never raise
                messages.append(f"solver error: {exc}")
                continue
            iterations += int(stats.get("iter_count", 0))
            status = str(stats.get("return_status", "unknown"))
            z = np.array(sol["x"], dtype=float).reshape(-1)
            if not np.all(np.isfinite(z)):
                messages.append(f"{status} (non-finite point)")
                continue
            z, residual = self._polish(z, r)
            best_residual = min(best_residual, residual)
            if not stats.get("success", False):
                messages.append(status)
                continue
            if residual >= self.settings.residual_tolerance:
                messages.append(f"{status} but equilibrium residual {residual:.3g}")
                continue
            record = SolverStats("ipopt", True, tried + status, iterations,
                                 time.perf_counter() - start)
            lam = np.array(sol["lam_g"], dtype=float).reshape(-1)
            return self._accept(z, sp, residual, tried + status, record, lam, start)
        record = SolverStats("ipopt", False, "; ".join(messages), iterations,
                             time.perf_counter() - start)
        return self._failure("no feasible equilibrium within the state and input boxes: "
                             + "; ".join(messages), best_residual, iterations, start, record)

    def _residual(self, z, r):
        eq, jac = self._equation(z, r)
        return np.array(eq, dtype=float).reshape(-1), np.array(jac, dtype=float)

    def _polish(self, z, r):
        """Newton steps on ``x = f + g u`` moving only the variables off their bounds."""
        z = np.clip(z, self._lbz, self._ubz)
        eq, jac = self._residual(z, r)
        residual = float(np.max(np.abs(eq)))
        margin = self.settings.bound_margin
        for _ in range(self.settings.newton_steps):
            if not np.isfinite(residual) or residual <= 1e-15:
                break
            free = (z > self._lbz + margin) & (z < self._ubz - margin)
            if not np.any(free):
                break
            step = np.linalg.lstsq(jac[:, free], -eq, rcond=None)[0]
            trial = z.copy()
            trial[free] += step
            trial = np.clip(trial, self._lbz, self._ubz)
            eq_t, jac_t = self._residual(trial, r)
            res_t = float(np.max(np.abs(eq_t)))
            if not res_t < residual:
                break
            z, eq, jac, residual = trial, eq_t, jac_t, res_t
        return z, residual


def check_feasible(model: Model, x_sp, estimate, weights=None,
                   settings: ReferenceSettings | None = None,
                   held_tolerance: float | None = None) -> FeasibilityReport:
    """Whether a setpoint has a model-feasible equilibrium for an estimate.

    Builds a :class:`ReferenceGenerator` and calls its
    :meth:`~ReferenceGenerator.check_feasible`; for repeated checks build the
    generator once instead.

    Parameters
    ----------
    model : Model
        The plant model.
    x_sp : array_like, shape (n,)
        Setpoint of the state.
    estimate : array_like, shape (l,)
        Parameter estimate ``r̂``.
    weights : array_like, shape (n,), optional
        State weights (see :class:`ReferenceGenerator`).
    settings : ReferenceSettings, optional
        Solver settings.
    held_tolerance : float, optional
        Maximum allowed distance of the held states from the setpoint.

    Returns
    -------
    FeasibilityReport
        Verdict, reason and the computed reference.
    """
    generator = ReferenceGenerator(model, weights, settings)
    return generator.check_feasible(x_sp, estimate, held_tolerance)
