"""The adaptive closed loop: estimator, reference generator, geodesic controller, plant.

Each step ``k`` (the paper's Section 4.3, "In summary"):

1. the plant's state is measured (with optional noise);
2. from ``estimator_start`` on, the moving-horizon estimator updates ``r̂``
   from the measured history (before, the estimate is held);
3. the reference generator gives a model-feasible ``(x*, u*)`` for the
   setpoint in force and ``r̂`` (wrong when ``r̂`` is wrong: the offset the
   estimator removes);
4. the controller joins ``x*`` to the measured state by a geodesic under
   ``M(·, r̂)`` and applies ``u = u* + ∫ K γ' ds``, saturated to the input box;
5. the plant moves with the *true* parameter.

Every solver failure is survived and counted: the estimator keeps its last
estimate, the reference generator its last feasible reference, and the
controller falls back to the straight line.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .mhe import MheSettings, MovingHorizonEstimator
from .reference import ReferenceGenerator
from .scenario import Scenario

__all__ = ["ClosedLoopResult", "estimator_settings", "simulate", "simulate_scenario"]


_FAULTS = ("geodesic_fallback", "estimator_failed", "reference_failed", "measurement_invalid",
           "saturated", "outside_box")


@dataclass
class ClosedLoopResult:
    """Per-step log of a closed-loop run (``K`` steps).

    Attributes
    ----------
    x : ndarray, shape (K + 1, n)
        True plant state.
    y : ndarray, shape (K + 1, n)
        Measured state (equal to ``x`` without noise).
    x_ref, u_ref : ndarray, shapes (K, n), (K, m)
        Reference ``(x*, u*)`` used at each step.
    u : ndarray, shape (K, m)
        Applied (saturated) input.
    estimate : ndarray, shape (K, l)
        ``r̂`` used at each step.
    distance : ndarray, shape (K,)
        Riemannian distance ``d_k`` between ``x*`` and the measured state under
        ``M(·, r̂_k)``.
    ratio : ndarray, shape (K - 1,)
        ``d_{k+1} / d_k`` (NaN where ``d_k`` is zero).
    saturated, geodesic_fallback, estimator_failed, reference_failed : ndarray of bool
        Per-step flags.
    measurement_invalid : ndarray of bool
        Steps whose measurement was not finite (input held).
    outside_box : ndarray of bool
        Steps at which the controller was called outside its certified boxes
        (measured state or ``x*`` outside the state box, ``r̂`` outside the
        parameter box); the input is still finite and saturated.
    timing_ms : dict of ndarray
        Wall time per step of ``geodesic`` (the controller call), ``mhe`` (NaN
        when not run), ``reference`` and ``control_step`` (all three).
    true_parameter : ndarray
        ``r`` of the plant.
    estimator_on : bool
        Whether the estimator ran.
    """

    x: np.ndarray
    y: np.ndarray
    x_ref: np.ndarray
    u_ref: np.ndarray
    u: np.ndarray
    estimate: np.ndarray
    distance: np.ndarray
    ratio: np.ndarray
    saturated: np.ndarray
    geodesic_fallback: np.ndarray
    estimator_failed: np.ndarray
    reference_failed: np.ndarray
    measurement_invalid: np.ndarray = None
    timing_ms: dict = field(default_factory=dict)
    outside_box: np.ndarray = None
    true_parameter: np.ndarray = None
    estimator_on: bool = True

    @property
    def faults(self) -> dict:
        """Counts of the fallbacks used (the ``faults`` block of ``summary.json``)."""
        return {name: int(np.sum(self._flag(name))) for name in _FAULTS}

    def fault_steps(self) -> dict:
        """Steps at which each fallback was used."""
        return {name: np.flatnonzero(self._flag(name)).tolist() for name in _FAULTS}

    def _flag(self, name) -> np.ndarray:
        v = getattr(self, name)
        return np.zeros(self.u.shape[0], dtype=bool) if v is None else v


def estimator_settings(scenario: Scenario) -> MheSettings:
    """The moving-horizon estimator's settings of a scenario's ``[estimator]`` table.

    Parameters
    ----------
    scenario : Scenario
        The scenario.

    Returns
    -------
    MheSettings
    """
    return MheSettings(prior_weight=scenario.prior_weight,
                       output_error=scenario.estimator_method == "output_error",
                       arrival_cost=scenario.arrival_cost)


def simulate_scenario(scenario: Scenario, controller, estimator_on: bool = True,
             mhe_settings: MheSettings | None = None, estimator=None,
             reference=None, measurement=None) -> ClosedLoopResult:
    """Run the scenario's closed loop.

    Parameters
    ----------
    scenario : Scenario
        Plant, true parameter, setpoints, estimator settings and noise.
    controller : object
        Anything with ``control(x, x_ref, u_ref, r_hat)`` returning an object
        with ``u``, ``distance``, ``saturated`` and ``fallback`` (e.g.
        :class:`~ccm_casadi.geodesic.GeodesicController`). It is reset first
        if it has a ``reset`` method.
    estimator_on : bool
        Run the moving-horizon estimator from ``scenario.estimator_start``
        (``False``: hold the initial estimate for the whole run).
    mhe_settings : MheSettings, optional
        Settings of the estimator (default: :func:`estimator_settings`).
    estimator : MovingHorizonEstimator, optional
        A prebuilt estimator (built once, reused across runs).
    reference : ReferenceGenerator, optional
        A prebuilt reference generator.
    measurement : callable, optional
        ``measurement(k, y) -> y`` applied to each (noisy) measurement, e.g. to
        model a sensor fault. A measurement that is not finite is not used: the
        previous input is held for that step and the step is counted in
        ``measurement_invalid``.

    Returns
    -------
    ClosedLoopResult
    """
    s = scenario
    model = s.model
    n, m, l, K = model.n, model.m, model.l, s.steps
    run_mhe = estimator_on and s.estimator_start is not None
    if run_mhe and estimator is None:
        estimator = MovingHorizonEstimator(model, s.horizon,
                                           mhe_settings or estimator_settings(s))
    if run_mhe:
        estimator.reset()  # a prebuilt estimator may hold the arrival cost of a previous run
    if reference is None:
        reference = ReferenceGenerator(model, weights=s.reference_weights)
    reference.reset()
    if hasattr(controller, "reset"):
        controller.reset()
    rng = np.random.default_rng(s.noise_seed)
    noise_std = np.zeros(n) if s.noise_std is None else np.asarray(s.noise_std, float)

    x = np.zeros((K + 1, n))
    y = np.zeros((K + 1, n))
    x[0] = s.x0
    x_ref, u_ref = np.zeros((K, n)), np.zeros((K, m))
    u, est = np.zeros((K, m)), np.zeros((K, l))
    dist = np.zeros(K)
    flags = {k: np.zeros(K, dtype=bool) for k in _FAULTS}
    timing = {k: np.full(K, np.nan) for k in ("geodesic", "mhe", "reference", "control_step")}
    r_hat = np.asarray(s.initial_estimate, dtype=float).copy()
    last_ref = None
    for k in range(K):
        y[k] = x[k] + noise_std * rng.standard_normal(n)
        if measurement is not None:
            y[k] = measurement(k, y[k].copy())
        t0 = time.perf_counter()
        if not np.all(np.isfinite(y[k])):
            # a sensor fault: nothing to estimate or control from; hold the last input
            flags["measurement_invalid"][k] = True
            est[k] = r_hat
            if last_ref is not None:
                x_ref[k], u_ref[k] = last_ref.x_ref, last_ref.u_ref
            u[k] = u[k - 1] if k > 0 else model.input_box.mean(axis=1)
            dist[k] = np.nan
            x[k + 1] = np.array(model.step(x[k], u[k], s.true_parameter)).ravel()
            continue
        if run_mhe and k >= s.estimator_start and k >= 1:
            t = time.perf_counter()
            res = estimator.update(y[:k + 1], u[:k], r_hat)
            timing["mhe"][k] = 1e3 * (time.perf_counter() - t)
            if res.success and np.all(np.isfinite(res.estimate)):
                r_hat = np.asarray(res.estimate, dtype=float)
            else:
                flags["estimator_failed"][k] = True
        est[k] = r_hat
        t = time.perf_counter()
        ref = reference.solve(s.setpoint_at(k), r_hat)
        timing["reference"][k] = 1e3 * (time.perf_counter() - t)
        if ref.success:
            last_ref = ref
        else:
            flags["reference_failed"][k] = True
            if last_ref is None:  # no feasible reference yet: hold the measured state
                last_ref = _hold(y[k], model)
        x_ref[k], u_ref[k] = last_ref.x_ref, last_ref.u_ref
        t = time.perf_counter()
        ctrl = controller.control(y[k], x_ref[k], u_ref[k], r_hat)
        timing["geodesic"][k] = 1e3 * (time.perf_counter() - t)
        timing["control_step"][k] = 1e3 * (time.perf_counter() - t0)
        u[k] = ctrl.u
        dist[k] = ctrl.distance
        flags["saturated"][k] = bool(ctrl.saturated)
        flags["geodesic_fallback"][k] = bool(ctrl.fallback)
        flags["outside_box"][k] = bool(getattr(ctrl, "outside_box", False))
        x[k + 1] = np.array(model.step(x[k], u[k], s.true_parameter)).ravel()
    y[K] = x[K] + noise_std * rng.standard_normal(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(dist[:-1] > 0, dist[1:] / dist[:-1], np.nan)
    if K and np.any(flags["measurement_invalid"]):
        y = np.where(np.isfinite(y), y, np.nan)
    return ClosedLoopResult(x=x, y=y, x_ref=x_ref, u_ref=u_ref, u=u, estimate=est,
                            distance=dist, ratio=ratio, timing_ms=timing,
                            true_parameter=np.asarray(s.true_parameter, float),
                            estimator_on=run_mhe, **flags)


@dataclass
class _Held:
    x_ref: np.ndarray
    u_ref: np.ndarray


def _hold(x, model):
    """A stand-in reference when none was ever feasible: the state itself, mid input."""
    return _Held(np.asarray(x, float).copy(), model.input_box.mean(axis=1))


# The parts-based simulate(model, controller, estimator, reference, ...) replaces
# this alias (issue 12); run.py and the tests already call simulate_scenario.
simulate = simulate_scenario
