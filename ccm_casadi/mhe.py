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

The decision variable is the parameter normalised to the unit box,
``z = (r̂ − r_min) / (r_max − r_min) ∈ [0, 1]^ℓ``. The IPOPT ``nlpsol`` is
built once for the fixed horizon; each call only sets the parameter vector
(window data, step weights, previous estimate).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .errors import ModelError, ScenarioError
from .model import Model

__all__ = ["MheSettings", "EstimateResult", "MovingHorizonEstimator"]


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
        Fewest measured steps needed for an estimate; with fewer the call
        returns the previous estimate with ``success=False``.
    max_iter : int
        IPOPT ``max_iter`` (0 forces a failure, which tests use).
    output_error : bool
        ``False`` (default): the paper's prediction-error form, each
        ``x_{i+1}`` predicted from the *measured* ``x_i``. ``True``: the
        output-error form, which also estimates the window's first state
        ``ξ`` and compares the measurements with the trajectory simulated
        from ``ξ`` with ``r̂``; it is not biased by measurement noise in the
        regressor (the prediction-error form is: noise on ``x_i`` enters
        the prediction), at the price of ``n`` more decision variables.
    tol : float
        IPOPT ``tol``.
    acceptable_tol : float
        IPOPT ``acceptable_tol``.
    print_level : int
        IPOPT ``print_level`` (0 is silent; the banner is always suppressed).
    ipopt_options : dict
        Further IPOPT options (names without the ``ipopt.`` prefix); they
        override the ones above.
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


@dataclass
class EstimateResult:
    """Outcome of one estimator update.

    Parameters
    ----------
    estimate : ndarray, shape (l,)
        The new estimate (inside the parameter box), or the previous estimate
        when ``success`` is false.
    success : bool
        Whether IPOPT converged to a finite point from valid data.
    iterations : int
        IPOPT iterations.
    seconds : float
        Wall time of the call.
    message : str
        IPOPT return status or the reason of a failure.
    cost : float
        Value of the objective at ``estimate`` as returned by IPOPT (NaN on
        failure).
    steps : int
        Number of measured steps used (at most the horizon).
    """

    estimate: np.ndarray
    success: bool
    iterations: int
    seconds: float
    message: str
    cost: float = float("nan")
    steps: int = 0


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
    ScenarioError
        If the horizon or a setting is out of range.
    """

    def __init__(self, model: Model, horizon: int, settings: MheSettings | None = None):
        self.model = model
        self.settings = settings if settings is not None else MheSettings()
        s = self.settings
        if int(horizon) != horizon or horizon < 1:
            raise ScenarioError(f"MHE horizon must be a positive integer, got {horizon}")
        self.horizon = N = int(horizon)
        if not (0 < s.forgetting <= 1):
            raise ScenarioError(f"MHE forgetting must be in (0, 1], got {s.forgetting}")
        if not (np.isfinite(s.prior_weight) and s.prior_weight >= 0):
            raise ScenarioError(f"MHE prior_weight must be >= 0, got {s.prior_weight}")
        if not (1 <= s.min_steps <= N):
            raise ScenarioError(f"MHE min_steps must be in [1, {N}], got {s.min_steps}")
        n, m, l = model.n, model.m, model.l
        sw = np.ones(n) if s.state_weights is None else np.asarray(s.state_weights, float)
        if sw.shape != (n,) or not np.all(np.isfinite(sw)) or np.any(sw < 0):
            raise ScenarioError(f"MHE state_weights must be {n} non-negative numbers, "
                                f"got {s.state_weights}")
        self._lo = model.parameter_box[:, 0].copy()
        self._width = model.parameter_box[:, 1] - model.parameter_box[:, 0]
        scale = ca.DM(sw / (model.state_box[:, 1] - model.state_box[:, 0]))

        z = ca.SX.sym("z", l)
        X = ca.SX.sym("X", n, N + 1)
        U = ca.SX.sym("U", m, N)
        w = ca.SX.sym("w", N)
        z_prev = ca.SX.sym("z_prev", l)
        r = ca.DM(self._lo) + ca.DM(self._width) * z
        data = 0
        start = ca.SX.sym("start", N + 1)  # 1 up to the first measured slot, then 0
        if s.output_error:
            xi = ca.SX.sym("xi", n)  # estimated first state of the window
            x_hat = xi
            for i in range(N):
                x_hat = start[i + 1] * xi + (1 - start[i + 1]) * model.step(x_hat, U[:, i], r)
                data += w[i] * ca.sumsqr(scale * (X[:, i + 1] - x_hat))
            # the measured first state of the window: the last slot where start = 1
            first = ca.mtimes(X, start - ca.vertcat(start[1:], 0))
            data += ca.sumsqr(scale * (first - xi)) * ca.fmax(ca.mmax(w), 0)
            decision = ca.vertcat(z, xi)
        else:
            for i in range(N):
                res = scale * (X[:, i + 1] - model.step(X[:, i], U[:, i], r))
                data += w[i] * ca.sumsqr(res)
            decision = z
        total = ca.fmax(ca.sum1(w), 1e-300)
        objective = data / total + s.prior_weight * ca.sumsqr(z - z_prev)
        p = ca.vertcat(ca.vec(X), ca.vec(U), w, z_prev, start)
        options = {"print_time": False, "error_on_fail": False,
                   "ipopt.print_level": s.print_level, "ipopt.sb": "yes",
                   "ipopt.max_iter": s.max_iter, "ipopt.tol": s.tol,
                   "ipopt.acceptable_tol": s.acceptable_tol}
        options.update({f"ipopt.{k}": v for k, v in s.ipopt_options.items()})
        self._solver = ca.nlpsol("mhe", "ipopt", {"x": decision, "p": p, "f": objective},
                                 options)
        wide = model.state_box + np.array([-1.0, 1.0]) * (model.state_box[:, 1:] -
                                                          model.state_box[:, :1])
        self._lbx = np.concatenate([np.zeros(l), wide[:, 0]]) if s.output_error else 0.0
        self._ubx = np.concatenate([np.ones(l), wide[:, 1]]) if s.output_error else 1.0
        self._age_weights = s.forgetting ** np.arange(N - 1, -1, -1, dtype=float)
        self._x_fill = model.state_box.mean(axis=1)
        self._u_fill = model.input_box.mean(axis=1)

    def update(self, states, inputs, previous_estimate) -> EstimateResult:
        """Estimate ``r̂`` from the measured history, warm-started at the previous one.

        Only the last ``horizon`` steps are used; with fewer steps the empty
        slots of the window get weight 0. Never raises for bad data or a solver
        failure: the previous estimate is returned with ``success=False``.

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
        n, m, l, N = self.model.n, self.model.m, self.model.l, self.horizon
        prev = np.array(previous_estimate, dtype=float).reshape(-1)
        if prev.shape != (l,):
            raise ModelError(f"previous estimate has {prev.size} entries, expected {l}")

        def fail(message, iterations=0, steps=0):
            return EstimateResult(prev.copy(), False, iterations, time.perf_counter() - start,
                                  message, float("nan"), steps)

        X = np.asarray(states, dtype=float)
        U = np.asarray(inputs, dtype=float)
        if U.ndim == 1 and m == 1:
            U = U.reshape(-1, 1)
        if X.ndim != 2 or X.shape[1] != n or U.ndim != 2 or U.shape[1] != m \
                or X.shape[0] != U.shape[0] + 1:
            return fail(f"states {X.shape} and inputs {U.shape} are not (k+1, {n}) and "
                        f"(k, {m})")
        k = min(U.shape[0], N)
        if k < self.settings.min_steps:
            return fail(f"{k} measured steps, at least {self.settings.min_steps} needed", 0, k)
        Xw, Uw = X[X.shape[0] - k - 1:], U[U.shape[0] - k:]
        if not (np.all(np.isfinite(Xw)) and np.all(np.isfinite(Uw))):
            return fail("non-finite measurement in the estimation window", 0, k)
        if not np.all(np.isfinite(prev)):
            return fail("previous estimate is not finite", 0, k)

        X_full = np.tile(self._x_fill, (N + 1, 1))
        U_full = np.tile(self._u_fill, (N, 1))
        X_full[N - k:] = Xw
        U_full[N - k:] = Uw
        w = self._age_weights.copy()
        w[:N - k] = 0.0
        z_prev = np.clip((prev - self._lo) / self._width, 0.0, 1.0)
        # rows of X_full / U_full are x_i / u_i: row-major flattening equals vec() of
        # the n x (N+1) / m x N symbol matrices (column-major)
        start_mask = np.zeros(N + 1)
        start_mask[:N - k + 1] = 1.0
        p = np.concatenate([X_full.reshape(-1), U_full.reshape(-1), w, z_prev, start_mask])
        x0 = np.concatenate([z_prev, Xw[0]]) if self.settings.output_error else z_prev
        try:
            sol = self._solver(x0=x0, p=p, lbx=self._lbx, ubx=self._ubx)
            stats = self._solver.stats()
        except Exception as exc:  # CasADi evaluation error: report, never raise
            return fail(f"solver error: {exc}", 0, k)
        iterations = int(stats.get("iter_count", 0))
        status = str(stats.get("return_status", "unknown"))
        z = np.array(sol["x"], dtype=float).reshape(-1)[:l]
        cost = float(sol["f"])
        if not stats.get("success", False):
            return fail(f"IPOPT: {status}", iterations, k)
        if not (np.all(np.isfinite(z)) and np.isfinite(cost)):
            return fail(f"IPOPT: {status} but the solution is not finite", iterations, k)
        estimate = self._lo + self._width * np.clip(z, 0.0, 1.0)
        return EstimateResult(estimate, True, iterations, time.perf_counter() - start, status,
                              cost, k)
