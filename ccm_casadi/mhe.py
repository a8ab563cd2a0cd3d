"""Moving-horizon estimation of the constant uncertain parameter (paper eq. MHEP).

Over the last ``N`` measured steps the estimator solves

    min_{r̂ ∈ ℛ}  (1 / Σ_i w_i) Σ_i w_i ‖W (x_i − f(r̂, x_{i−1}) − g(r̂, x_{i−1}) u_{i−1})‖²
                 + ρ ‖(r̂ − r̂_prev) / (r_max − r_min)‖²

with one ``r̂`` for the whole window (the paper assigns ``r̂_k = r̂_{k−1}``
under the assumption of a constant parameter, so a single constant estimate is
the same problem). ``W = diag(state_weights / state box width)`` makes the
prediction errors of differently scaled states comparable, ``w_i`` are the
per-step weights (``forgetting ** age`` for the steps with data, 0 for the
empty slots of a window that is not yet full) and the small prior ``ρ`` keeps
the problem well posed when the data do not excite every parameter.

With ``arrival_cost`` (output-error form only) the data that have left the
window are not forgotten: an extended Kalman filter on the augmented state
``(x, r̂)`` processes each measurement as it leaves the window (its mean
propagated through the model, its covariance linearised at the estimator's own
smoothed estimate of that time where there is one, in the manner of the EKF
arrival-cost update of Rao, Rawlings and Mayne, 2003), and the window's first
state and the parameter pay the
quadratic arrival cost ``‖(S ξ, z) − m‖²_{P⁻¹}`` of its mean ``m`` and
covariance ``P``. For a constant parameter this approximates the
full-information estimate over the whole run at the cost of a fixed window.

The decision variable is the parameter normalised to the unit box,
``z = (r̂ − r_min) / (r_max − r_min) ∈ [0, 1]^ℓ``. The IPOPT ``nlpsol`` is
built once for the fixed horizon; each call only sets the parameter vector
(window data, step weights, previous estimate).

With ``MheSettings(solver="newton")`` each call first runs the projected
Newton method of :mod:`ccm_casadi.newton` on the same objective (exact
gradient and Hessian from one CasADi Function, warm-started at the previous
estimate), and IPOPT only when it fails. The problem being a small smooth
bound-constrained least-squares fit, both reach the same minimiser (tested to
1e-9 inside the box; with the minimiser on a face of the box IPOPT, an
interior-point method, stops about 1e-6 inside it where the projected Newton
method lands on it); Newton needs two to four evaluations where IPOPT's setup
alone costs more.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .errors import ConfigError, ModelError
from .model import Model
from .newton import projected_newton
from .protocols import old_verb
from .solvers import BufferedCall, SolverStats, ipopt_options
from .values import is_integral, is_real

__all__ = ["MheSettings", "EstimateResult", "MovingHorizonEstimator", "HeldEstimate",
           "cramer_rao_bound"]

_SOLVERS = ("ipopt", "newton")


@dataclass(frozen=True)
class MheSettings:
    """Settings of the moving-horizon estimator.

    Parameters
    ----------
    prior_weight : float
        Weight ``ρ`` of the prior ``‖(r̂ − r̂_prev) / box width‖²`` relative to
        the *mean* weighted squared prediction error of one step. Small: it is
        a tie-breaker, not a filter (with noise-free data it biases the
        estimate by about ``ρ / (ρ + sensitivity²)`` of the prior's distance).
    state_weights : tuple of float, optional
        Extra weight of each state's prediction error (after scaling by the
        state box width); default all ones.
    forgetting : float
        Weight of a step relative to the next newer one, in ``(0, 1]``; the
        newest step has weight 1.
    min_steps : int
        Fewest measured steps needed for an estimate (steps whose residual
        reads a non-finite measurement do not count); with fewer the call
        returns the previous estimate with ``success=False``.
    max_iter : int
        IPOPT ``max_iter`` (0 forces a failure of IPOPT, which tests use; with
        ``solver="newton"`` a converged Newton solve never reaches IPOPT,
        whose fallback ``newton_max_iter`` caps instead).
    output_error : bool
        ``False`` (default): the paper's prediction-error form, each
        ``x_{i+1}`` predicted from the *measured* ``x_i``. ``True``: the
        output-error form, which also estimates the window's first state
        ``ξ`` and compares the measurements with the trajectory simulated
        from ``ξ`` with ``r̂``; it is not biased by measurement noise in the
        regressor (the prediction-error form is: noise on ``x_i`` enters
        the prediction), at the price of ``n`` more decision variables.
    arrival_cost : bool
        Summarise the data that left the window in a quadratic arrival cost
        on ``(ξ, r̂)`` (see the module docstring). Needs ``output_error`` and
        ``forgetting = 1`` (it assumes a constant parameter). The estimator
        then keeps state between calls: :meth:`MovingHorizonEstimator.reset`
        starts a new run, and a history that does not extend the one already
        summarised restarts the summary from that history.
    arrival_state_noise : float
        Variance of a fictitious process noise on the state in the arrival
        cost's filter, relative to the (box-scaled) measurement noise. Without
        it the filter's state becomes a deterministic function of the
        parameter and its information matrix is singular to working precision
        (measured on the CSTR: a negative eigenvalue and a condition number of
        1e13 after 120 steps), which stalls IPOPT; 1e-2 keeps it invertible
        and the estimates within about 1 % of the full-information ones
        (measured on the CSTR with 1 % noise).
    tol : float
        IPOPT ``tol``.
    acceptable_tol : float
        IPOPT ``acceptable_tol``.
    print_level : int
        IPOPT ``print_level`` (0 is silent; the banner is always suppressed).
    ipopt_options : dict
        Further IPOPT options (names without the ``ipopt.`` prefix); they
        override the ones above.
    solver : str
        ``"ipopt"`` (default) or ``"newton"``: the projected Newton method
        first, IPOPT when it fails (see the module docstring).
    newton_max_iter : int
        Iterations of the projected Newton method before IPOPT takes over.

    Raises
    ------
    ConfigError
        If a value is out of range or the arrival cost is asked for without
        the output-error form or with forgetting.
    """

    prior_weight: float = 1e-10
    state_weights: tuple | None = None
    forgetting: float = 1.0
    min_steps: int = 1
    max_iter: int = 100
    tol: float = 1e-14
    acceptable_tol: float = 1e-10
    print_level: int = 0
    ipopt_options: dict = field(default_factory=dict)
    output_error: bool = False
    arrival_cost: bool = False
    arrival_state_noise: float = 1e-2
    solver: str = "ipopt"
    newton_max_iter: int = 30

    def __post_init__(self):
        def bad(name, expected):
            raise ConfigError(f"MheSettings.{name} must be {expected}, got "
                              f"{getattr(self, name)!r}")

        if not (is_real(self.prior_weight) and self.prior_weight >= 0):
            bad("prior_weight", "a number >= 0")
        if not (is_real(self.forgetting) and 0 < self.forgetting <= 1):
            bad("forgetting", "a number in (0, 1]")
        for name in ("min_steps", "newton_max_iter"):
            if not (is_integral(getattr(self, name)) and getattr(self, name) >= 1):
                bad(name, "a positive integer")
        if not (is_integral(self.max_iter) and self.max_iter >= 0):
            bad("max_iter", "a non-negative integer")
        if not (is_integral(self.print_level) and 0 <= self.print_level <= 12):
            bad("print_level", "an integer in [0, 12]")
        for name in ("tol", "acceptable_tol", "arrival_state_noise"):
            if not (is_real(getattr(self, name)) and getattr(self, name) > 0):
                bad(name, "a positive number")
        for name in ("output_error", "arrival_cost"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                bad(name, "True or False")
        if not isinstance(self.ipopt_options, dict):
            bad("ipopt_options", "a dict")
        if self.solver not in _SOLVERS:
            bad("solver", f"one of {_SOLVERS}")
        if self.arrival_cost and not self.output_error:
            raise ConfigError("MheSettings.arrival_cost needs the output-error form "
                              "(output_error=True, method = 'output_error')")
        if self.arrival_cost and self.forgetting != 1:
            raise ConfigError("MheSettings.arrival_cost assumes a constant parameter: "
                              f"forgetting must be 1, got {self.forgetting}")


#: Initial covariance of the arrival cost's filter, in box-scaled units (std 100 box widths:
#: no prior information).
_PRIOR_COVARIANCE = 1e4


@dataclass
class EstimateResult:
    """Outcome of one estimator update.

    Parameters
    ----------
    estimate : ndarray, shape (l,)
        The new estimate (inside the parameter box), or the previous estimate
        when ``success`` is false.
    success : bool
        Whether the solver converged to a finite point from valid data.
    iterations : int
        Solver iterations (Newton and IPOPT).
    seconds : float
        Wall time of the call.
    status : str
        The solver's return status or the reason of a failure.
    cost : float
        Value of the objective at ``estimate`` (NaN on failure).
    steps : int
        Number of measured steps used (at most the horizon).
    stats : SolverStats or None
        What the solver did (None when no solve was attempted).
    """

    estimate: np.ndarray
    success: bool
    iterations: int
    seconds: float
    status: str
    cost: float = float("nan")
    steps: int = 0
    stats: SolverStats | None = None

    @property
    def message(self) -> str:
        """The same as :attr:`status` (the field's name before the protocols)."""
        return self.status


def _window_objective(model: Model, N: int, s: MheSettings, scale, lo, width) -> tuple:
    """The window's decision, parameters and weighted least-squares objective (symbols).

    ``r = lo + width ⊙ z`` with ``z ∈ [0, 1]ˡ``. Equation error: the one-step
    residuals of the measured states. Output error (``s.output_error``): the
    decision is ``(z, ξ)`` with ``ξ`` the window's first state, the states are
    simulated from it, and an arrival cost ``(s − m)ᵀ Λ (s − m)`` on
    ``s = (S ξ, z)`` is added (``Λ = 0`` when unused).
    """
    n, m, l = model.n, model.m, model.l
    z = ca.SX.sym("z", l)
    X = ca.SX.sym("X", n, N + 1)
    U = ca.SX.sym("U", m, N)
    w = ca.SX.sym("w", N)
    z_prev = ca.SX.sym("z_prev", l)
    r = ca.DM(lo) + ca.DM(width) * z
    data = 0
    start = ca.SX.sym("start", N + 1)  # 1 up to the first measured slot, then 0
    if s.output_error:
        xi = ca.SX.sym("xi", n)  # estimated first state of the window
        x_hat = xi
        for i in range(N):
            x_hat = start[i + 1] * xi + (1 - start[i + 1]) * model.step(x_hat, U[:, i], r)
            data += w[i] * ca.sumsqr(scale * (X[:, i + 1] - x_hat))
        # the measured first state of the window: the last slot where start = 1; it is
        # k = N + 1 − Σ start steps older than the newest, so it is weighted forgetting^k
        first = ca.mtimes(X, start - ca.vertcat(start[1:], 0))
        data += ca.sumsqr(scale * (first - xi)) * s.forgetting ** (N + 1 - ca.sum1(start))
        decision = ca.vertcat(z, xi)
        arrival_mean = ca.SX.sym("arrival_mean", n + l)
        arrival_info = ca.SX.sym("arrival_info", n + l, n + l)
        dev = ca.vertcat(scale * xi, z) - arrival_mean
        data += ca.bilin(arrival_info, dev, dev)
    else:
        for i in range(N):
            res = scale * (X[:, i + 1] - model.step(X[:, i], U[:, i], r))
            data += w[i] * ca.sumsqr(res)
        decision = z
    total = ca.fmax(ca.sum1(w), 1e-300)
    objective = data / total + s.prior_weight * ca.sumsqr(z - z_prev)
    p = ca.vertcat(ca.vec(X), ca.vec(U), w, z_prev, start)
    if s.output_error:
        p = ca.vertcat(p, arrival_mean, ca.vec(arrival_info))
    return decision, p, objective


def _augmented_step(model: Model, scale, lo, width) -> BufferedCall:
    """One step of the augmented state ``s = (S x, z)`` and its Jacobian (arrival cost)."""
    n, m, l = model.n, model.m, model.l
    sx, u_sym = ca.SX.sym("sx", n + l), ca.SX.sym("u", m)
    x_of = sx[:n] / scale
    s_next = ca.vertcat(scale * model.step(x_of, u_sym, ca.DM(lo) + ca.DM(width) * sx[n:]),
                        sx[n:])
    return BufferedCall(ca.Function(
        "augmented_step", [sx, u_sym], [s_next, ca.densify(ca.jacobian(s_next, sx))]))


class MovingHorizonEstimator:
    """Least-squares estimate of a constant parameter over a moving window.

    Parameters
    ----------
    model : Model
        The plant model; the estimate is confined to its parameter box.
    horizon : int
        Number ``N`` of most recent one-step predictions in the window.
    settings : MheSettings, optional
        Estimator and IPOPT settings; default ``MheSettings()``.

    Raises
    ------
    ConfigError
        If the horizon, ``min_steps`` or the state weights do not fit the model.
    """

    def __init__(self, model: Model, horizon: int, settings: MheSettings | None = None):
        self.model = model
        self.settings = settings if settings is not None else MheSettings()
        s = self.settings
        if not (is_integral(horizon) and horizon >= 1):
            raise ConfigError(f"MHE horizon must be a positive integer, got {horizon!r}")
        self.horizon = N = int(horizon)
        if not s.min_steps <= N:
            raise ConfigError(f"MheSettings.min_steps must be in [1, horizon = {N}], got "
                              f"{s.min_steps}")
        n, l = model.n, model.l
        sw = np.ones(n) if s.state_weights is None else np.asarray(s.state_weights, float)
        if sw.shape != (n,) or not np.all(np.isfinite(sw)) or np.any(sw < 0):
            raise ConfigError(f"MheSettings.state_weights must be {n} non-negative numbers, "
                              f"got {s.state_weights}")
        self._lo = model.parameter_box[:, 0].copy()
        self._width = model.parameter_box[:, 1] - model.parameter_box[:, 0]
        scale = ca.DM(sw / (model.state_box[:, 1] - model.state_box[:, 0]))

        decision, p, objective = _window_objective(model, N, s, scale, self._lo, self._width)
        options = ipopt_options(tol=s.tol, max_iter=s.max_iter, print_level=s.print_level,
                                extra={"acceptable_tol": s.acceptable_tol, **s.ipopt_options},
                                error_on_fail=False)
        self._solver = ca.nlpsol("mhe", "ipopt", {"x": decision, "p": p, "f": objective},
                                 options)
        hess, grad = ca.hessian(objective, decision)
        self._newton = None
        if s.solver == "newton":
            # one packed output (f, ∇f, H): a CasADi call costs a conversion per argument
            self._newton = BufferedCall(ca.Function(
                "mhe_newton", [decision, p],
                [ca.densify(ca.vertcat(objective, grad, ca.vec(hess)))]))
        wide = model.state_box + np.array([-1.0, 1.0]) * (model.state_box[:, 1:] -
                                                          model.state_box[:, :1])
        self._lbx = np.concatenate([np.zeros(l), wide[:, 0]]) if s.output_error else 0.0
        self._ubx = np.concatenate([np.ones(l), wide[:, 1]]) if s.output_error else 1.0
        self._age_weights = s.forgetting ** np.arange(N - 1, -1, -1, dtype=float)
        self._x_fill = model.state_box.mean(axis=1)
        self._u_fill = model.input_box.mean(axis=1)
        self._transition = _augmented_step(model, scale, self._lo, self._width)
        self._scale = np.asarray(scale, float).ravel()
        self.reset()

    def reset(self):
        """Forget the arrival cost's summary of past data (start a new run).

        Only matters with ``arrival_cost``; the estimator is otherwise stateless.
        """
        # The summary covers the measurements before history index `_arrival_time`:
        # mean and covariance of s = (S x, z) at that time; `_processed` keeps the
        # summarised rows so that a different history is noticed.
        self._arrival_time = 0
        self._arrival_mean = None
        self._arrival_cov = None
        self._processed = (np.zeros((0, self.model.n)), np.zeros((0, self.model.m)))
        self._smoothed = None  # (history index, s) of the last solution's window start

    def _advance_arrival(self, X, U, first, z_prev):
        """Move the arrival cost's summary forward to history index ``first``."""
        n, l = self.model.n, self.model.l
        t = self._arrival_time
        seen_x, seen_u = self._processed
        if t > first or not (np.array_equal(X[:t], seen_x, equal_nan=True)
                             and np.array_equal(U[:t], seen_u)):
            self.reset()
            t = 0
        if t == first:
            return
        if self._arrival_mean is None:
            # the prior's mean only sets the first linearisation point (its covariance is
            # huge): the smoothed estimate of the solve whose window started at 0 if there
            # is one, else the previous estimate
            mean0 = np.concatenate([self._scale * np.nan_to_num(X[0]), z_prev])
            if self._smoothed is not None and self._smoothed[0] == 0:
                mean0 = self._smoothed[1].copy()
            self._arrival_mean = mean0
            self._arrival_cov = _PRIOR_COVARIANCE * np.eye(n + self.model.l)
        mean, P = self._arrival_mean, self._arrival_cov
        for j in range(t, first):
            # measurement update with y_j (H = [I 0], unit noise in scaled units);
            # a measurement that is not finite carries no information
            if np.all(np.isfinite(X[j])):
                innovation = self._scale * X[j] - mean[:n]
                gain = np.linalg.solve(P[:n, :n] + np.eye(n), P[:n, :]).T
                mean = mean + gain @ innovation
                P = P - gain @ P[:n, :]
            # time update through u_j: the mean is propagated, the covariance linearised at
            # the smoothed estimate of the solve whose window started at j when there is one
            lin = mean
            if self._smoothed is not None and self._smoothed[0] == j:
                lin = self._smoothed[1]
            lin = np.concatenate([lin[:n], np.clip(lin[n:], 0.0, 1.0)])
            J = self._transition(lin, U[j])[1].reshape(n + l, n + l, order="F")
            clipped = np.concatenate([mean[:n], np.clip(mean[n:], 0.0, 1.0)])
            mean = self._transition(clipped, U[j])[0]
            P = J @ P @ J.T
            P[:n, :n] += self.settings.arrival_state_noise * np.eye(n)
            P = 0.5 * (P + P.T)
        self._arrival_mean, self._arrival_cov = mean, P
        self._arrival_time = first
        self._processed = (X[:first].copy(), U[:first].copy())

    def step(self, states, inputs, previous_estimate) -> EstimateResult:
        """Estimate ``r̂`` from the measured history, warm-started at the previous one.

        Only the last ``horizon`` steps are used; with fewer steps the empty
        slots of the window get weight 0, and so do the residuals that read a
        measurement that is not finite (a sensor fault; in the output-error
        form a window starts at its first finite state, and a non-finite input
        in it is refused). Never raises for bad data or a solver failure: the
        previous estimate is returned with ``success=False``.

        Parameters
        ----------
        states : array_like, shape (k + 1, n)
            Measured states ``x_0 … x_k`` (oldest first).
        inputs : array_like, shape (k, m)
            Applied inputs ``u_0 … u_{k−1}``.
        previous_estimate : array_like, shape (l,)
            The current estimate; prior centre, initial guess and fallback.

        Returns
        -------
        EstimateResult
            The new estimate and the solve's status.

        Raises
        ------
        ModelError
            If ``previous_estimate`` does not have ``l`` entries (then there is
            nothing meaningful to fall back to).
        """
        start = time.perf_counter()
        l = self.model.l
        prev = np.array(previous_estimate, dtype=float).reshape(-1)
        if prev.shape != (l,):
            raise ModelError(f"previous estimate has {prev.size} entries, expected {l}")
        x0, p, first, k = self._problem(states, inputs, prev)
        if x0 is None:
            return self._fail(prev, p, start, steps=k)
        z, cost, record = self._solve(x0, p, start)
        if record is None:
            return self._fail(prev, cost, start, steps=k)
        if not record.success:
            return self._fail(prev, f"IPOPT: {record.status}", start, record, k)
        if not (np.all(np.isfinite(z)) and np.isfinite(cost)):
            return self._fail(prev, f"IPOPT: {record.status} but the solution is not finite",
                              start, record, k)
        zl = np.clip(z[:l], 0.0, 1.0)
        if self.settings.arrival_cost:
            self._smoothed = (first, np.concatenate([self._scale * z[l:], zl]))
        return EstimateResult(self._lo + self._width * zl, True, record.iterations,
                              time.perf_counter() - start, record.status, cost, k, record)

    update = old_verb(step, "update")

    def _fail(self, prev, message, start, stats=None, steps=0):
        iterations = 0 if stats is None else stats.iterations
        return EstimateResult(prev.copy(), False, iterations, time.perf_counter() - start,
                              message, float("nan"), steps, stats)

    def _problem(self, states, inputs, prev):
        """``(x0, p, first, k)`` of the window's NLP, or ``(None, reason, None, k)``."""
        n, m, l, N = self.model.n, self.model.m, self.model.l, self.horizon
        X = np.asarray(states, dtype=float)
        U = np.asarray(inputs, dtype=float)
        if U.ndim == 1 and m == 1:
            U = U.reshape(-1, 1)
        if X.ndim == 1 and n == 1:  # a one-state plant's states as a plain vector, as its inputs
            X = X.reshape(-1, 1)
        if X.ndim != 2 or X.shape[1] != n or U.ndim != 2 or U.shape[1] != m \
                or X.shape[0] != U.shape[0] + 1:
            return (None, f"states {X.shape} and inputs {U.shape} are not (k+1, {n}) and "
                    f"(k, {m})", None, 0)
        k = min(U.shape[0], N)
        if k < self.settings.min_steps:
            return None, f"{k} measured steps, at least {self.settings.min_steps} needed", None, k
        if not np.all(np.isfinite(prev)):
            return None, "previous estimate is not finite", None, k
        window = self._window(X, U, k)
        if isinstance(window, str):
            return None, window, None, k
        Xw, Uw, usable = window
        k = Uw.shape[0]
        X_full = np.tile(self._x_fill, (N + 1, 1))
        U_full = np.tile(self._u_fill, (N, 1))
        X_full[N - k:] = Xw
        U_full[N - k:] = Uw
        w = self._age_weights.copy()
        w[:N - k] = 0.0
        w[N - k:][~usable] = 0.0
        z_prev = np.clip((prev - self._lo) / self._width, 0.0, 1.0)
        # rows of X_full / U_full are x_i / u_i: row-major flattening equals vec() of
        # the n x (N+1) / m x N symbol matrices (column-major)
        start_mask = np.zeros(N + 1)
        start_mask[:N - k + 1] = 1.0
        p = np.concatenate([X_full.reshape(-1), U_full.reshape(-1), w, z_prev, start_mask])
        first = X.shape[0] - k - 1  # history index of the window's first state
        if self.settings.output_error:
            nl = n + l
            mean, info = np.zeros(nl), np.zeros((nl, nl))
            if self.settings.arrival_cost:
                if not np.all(np.isfinite(U[:first])):
                    return (None, "non-finite input before the window: the arrival cost "
                            "cannot summarise it", None, k)
                self._advance_arrival(X, U, first, z_prev)
                if first > 0:
                    mean = self._arrival_mean
                    info = np.linalg.inv(self._arrival_cov)
                    info = 0.5 * (info + info.T)
            p = np.concatenate([p, mean, info.reshape(-1, order="F")])
        x0 = np.concatenate([z_prev, Xw[0]]) if self.settings.output_error else z_prev
        return x0, p, first, k

    def _window(self, X, U, k):
        """``(states, inputs, usable)`` of the last ``k`` steps, or why there is no window.

        A measurement that is not finite (a sensor fault) carries no
        information: every residual that reads it gets weight 0 and its row the
        fill value, so one bad sample does not stop the estimator for a whole
        horizon. Equation error: residual ``i`` reads ``x_i``, ``u_i`` and
        ``x_{i+1}``. Output error: residual ``i`` reads ``x_{i+1}`` only, the
        window starts at its first finite state (earlier steps are dropped), and
        the inputs must all be finite (the states are simulated through them).
        """
        least = self.settings.min_steps
        Xw, Uw = X[X.shape[0] - k - 1:], U[U.shape[0] - k:]
        bad_x = ~np.all(np.isfinite(Xw), axis=1)
        if self.settings.output_error:
            drop = int(np.argmin(bad_x)) if not np.all(bad_x) else k + 1
            Xw, Uw, bad_x = Xw[drop:], Uw[drop:], bad_x[drop:]
            if not np.all(np.isfinite(Uw)):
                return "non-finite input in the estimation window"
            usable = ~bad_x[1:]
        else:
            bad_u = ~np.all(np.isfinite(Uw), axis=1)
            usable = ~(bad_x[:-1] | bad_x[1:] | bad_u)
        if int(np.sum(usable)) < least:
            return (f"{int(np.sum(usable))} usable measured steps in the window (the others "
                    f"read a non-finite measurement), at least {least} needed")
        Xw = np.where(bad_x[:, None], self._x_fill, Xw)
        Uw = np.where(np.isfinite(Uw), Uw, self._u_fill)
        return Xw, Uw, usable

    def _solve(self, x0, p, start):
        """``(decision, cost, SolverStats)``: Newton first if asked, else (or then) IPOPT.

        On a CasADi evaluation error the stats are None and the cost is the message.
        """
        lbx = np.broadcast_to(self._lbx, x0.shape)
        ubx = np.broadcast_to(self._ubx, x0.shape)
        tried = ""
        newton_iterations = 0
        if self._newton is not None:
            k = x0.size

            def fgh(v):
                out = self._newton(v, p)
                return out[0], out[1:k + 1], out[k + 1:].reshape(k, k)

            res = projected_newton(fgh, x0, lbx, ubx, max_iter=self.settings.newton_max_iter)
            if res.success:
                return res.x, res.f, SolverStats("newton", True, res.status, res.iterations,
                                                 time.perf_counter() - start)
            tried, newton_iterations = f"newton: {res.status}; ", res.iterations
        try:
            sol = self._solver(x0=x0, p=p, lbx=self._lbx, ubx=self._ubx)
            stats = self._solver.stats()
        except Exception as exc:  # CasADi evaluation error: report, never raise
            return None, f"{tried}solver error: {exc}", None
        record = SolverStats.from_casadi(stats, time.perf_counter() - start)
        record = SolverStats("ipopt", record.success, tried + record.status,
                             record.iterations + newton_iterations, record.seconds)
        return np.array(sol["x"], dtype=float).reshape(-1), float(sol["f"]), record


class HeldEstimate:
    """The estimator that keeps ``r̂`` at its initial value (the estimator-off run).

    It has the interface of :class:`MovingHorizonEstimator` (an
    :class:`~ccm_casadi.protocols.Estimator`): :meth:`step` returns the
    previous estimate, successfully, without looking at the data.

    Parameters
    ----------
    model : Model, optional
        The plant; when given, the size of the estimate is checked.
    """

    def __init__(self, model: Model | None = None):
        self.model = model

    def reset(self) -> None:
        """Nothing to forget."""

    def step(self, states, inputs, previous_estimate) -> EstimateResult:
        """Return the previous estimate unchanged.

        Parameters
        ----------
        states : array_like, shape (k + 1, n)
            Measured states (not used).
        inputs : array_like, shape (k, m)
            Applied inputs (not used).
        previous_estimate : array_like, shape (l,)
            The estimate to hold.

        Returns
        -------
        EstimateResult
            ``previous_estimate``, ``success=True``, status ``"held"``; a
            non-finite estimate is held with ``success=False``, status
            ``"non-finite estimate"``.

        Raises
        ------
        ModelError
            If a model was given and the estimate does not have ``l`` entries.
        """
        prev = np.array(previous_estimate, dtype=float).reshape(-1)
        if self.model is not None and prev.shape != (self.model.l,):
            raise ModelError(f"previous estimate has {prev.size} entries, expected "
                             f"{self.model.l}")
        ok = bool(np.all(np.isfinite(prev)))
        status = "held" if ok else "non-finite estimate"
        return EstimateResult(prev, ok, 0, 0.0, status, float("nan"), 0,
                              SolverStats("none", ok, status, 0, 0.0))


def cramer_rao_bound(model: Model, x_first, inputs, parameter, measurement_std) -> np.ndarray:
    """Cramér–Rao bound of the parameter from noisy measurements of a run.

    The measurements are ``y_i = x_i + v_i``, ``v_i ~ N(0, diag(σ²))``, for
    ``i = 0 … k`` along the trajectory ``x_(i+1) = f(r, x_i) + g(r, x_i) u_i``
    from ``x_0``; the unknowns are ``(x_0, r)`` and the inputs are taken as
    known (conditional on the inputs that were applied, as in the output-error
    estimator). The Fisher information ``Jᵀ Σ⁻¹ J`` of the stacked
    predictions is evaluated at the given ``x_0`` and ``r``; its inverse bounds
    the covariance of any unbiased estimator.

    Parameters
    ----------
    model : Model
        The plant model.
    x_first : array_like, shape (n,)
        The true first state ``x_0`` of the measured data.
    inputs : array_like, shape (k, m)
        The applied inputs ``u_0 … u_(k−1)``.
    parameter : array_like, shape (l,)
        The true parameter ``r``.
    measurement_std : array_like, shape (n,)
        Standard deviation ``σ`` of the measurement noise of each state (> 0).

    Returns
    -------
    ndarray, shape (l, l)
        The bound on the covariance of the parameter estimate (the ``r``
        block of the inverse Fisher information).

    Raises
    ------
    ModelError
        If a shape is wrong, ``σ`` is not positive or the information matrix
        is singular (the data do not determine ``r``).
    """
    n, m, l = model.n, model.m, model.l
    x_first = np.asarray(x_first, float).reshape(-1)
    U = np.asarray(inputs, float).reshape(-1, m)
    r_true = np.asarray(parameter, float).reshape(-1)
    std = np.asarray(measurement_std, float).reshape(-1)
    if x_first.shape != (n,) or r_true.shape != (l,) or std.shape != (n,):
        raise ModelError(f"cramer_rao_bound: x_first, parameter and measurement_std must have "
                         f"{n}, {l} and {n} entries")
    if not (np.all(np.isfinite(std)) and np.all(std > 0)):
        raise ModelError(f"cramer_rao_bound: measurement_std must be positive, got {std}")
    x0, r = ca.SX.sym("x0", n), ca.SX.sym("r", l)
    x, outputs = x0, [x0 / ca.DM(std)]
    for u in U:
        x = model.step(x, ca.DM(u), r)
        outputs.append(x / ca.DM(std))
    y = ca.vertcat(*outputs)
    jac = ca.Function("prediction_jacobian", [x0, r], [ca.jacobian(y, ca.vertcat(x0, r))])
    J = np.array(jac(x_first, r_true), float)
    fisher = J.T @ J
    if np.linalg.cond(fisher) > 1e14:
        raise ModelError("cramer_rao_bound: the Fisher information is singular: the data do "
                         "not determine the parameter")
    cov = np.linalg.inv(fisher)[n:, n:]
    return 0.5 * (cov + cov.T)
