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

:func:`simulate` takes the parts (any :class:`~ccm_casadi.protocols.Controller`,
:class:`~ccm_casadi.protocols.Estimator` and
:class:`~ccm_casadi.protocols.Reference`); :func:`simulate_scenario` builds
them from a :class:`~ccm_casadi.scenario.Scenario` and calls it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .errors import ConfigError
from .mhe import HeldEstimate, MheSettings, MovingHorizonEstimator
from .model import Model
from .reference import ReferenceGenerator
from .scenario import Scenario, Setpoint
from .values import is_integer

__all__ = ["ClosedLoopResult", "estimator_settings", "simulate", "simulate_scenario",
           "step_timings"]


_FAULTS = ("geodesic_fallback", "estimator_failed", "reference_failed", "measurement_invalid",
           "saturated", "outside_box")


@dataclass
class _Trajectory:
    """The per-step arrays of a run: states, measurements, references, inputs, estimates, d_k."""

    x: np.ndarray
    y: np.ndarray
    x_ref: np.ndarray
    u_ref: np.ndarray
    u: np.ndarray
    estimate: np.ndarray
    distance: np.ndarray


@dataclass
class ClosedLoopResult(_Trajectory):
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
    """Run the scenario's closed loop (builds the parts and calls :func:`simulate`).

    Parameters
    ----------
    scenario : Scenario
        Plant, true parameter, setpoints, estimator settings and noise.
    controller : Controller
        E.g. :class:`~ccm_casadi.geodesic.GeodesicController`.
    estimator_on : bool
        Run the moving-horizon estimator from ``scenario.estimator_start``
        (``False``: hold the initial estimate for the whole run, with
        :class:`~ccm_casadi.mhe.HeldEstimate`).
    mhe_settings : MheSettings, optional
        Settings of the estimator (default: :func:`estimator_settings`).
    estimator : Estimator, optional
        A prebuilt estimator (built once, reused across runs); default a
        :class:`~ccm_casadi.mhe.MovingHorizonEstimator` of the scenario.
    reference : Reference, optional
        A prebuilt reference generator; default a
        :class:`~ccm_casadi.reference.ReferenceGenerator` with the scenario's
        weights.
    measurement : callable, optional
        ``measurement(k, y) -> y`` applied to each (noisy) measurement (see
        :func:`simulate`).

    Returns
    -------
    ClosedLoopResult
    """
    s = scenario
    run_mhe = estimator_on and s.estimator_start is not None
    if not run_mhe:
        estimator = HeldEstimate(s.model)
    elif estimator is None:
        estimator = MovingHorizonEstimator(s.model, s.horizon,
                                           mhe_settings or estimator_settings(s))
    if reference is None:
        reference = ReferenceGenerator(s.model, weights=s.reference_weights)
    return simulate(s.model, controller, estimator, reference, s.x0, s.setpoints,
                    s.true_parameter, s.steps, initial_estimate=s.initial_estimate,
                    estimator_start=s.estimator_start if run_mhe else None,
                    noise_std=s.noise_std, noise_seed=s.noise_seed, measurement=measurement)


def _setpoint_schedule(setpoints, n: int):
    """``k -> x_sp`` of a constant setpoint or a list of ``Setpoint`` / ``(step, x)``."""
    try:
        constant = np.asarray(setpoints, dtype=float)
    except (TypeError, ValueError):  # a ragged list of (step, x) pairs or Setpoints
        constant = None
    if constant is not None and constant.shape == (n,):
        return lambda k: constant
    table = []
    for sp in setpoints:
        if isinstance(sp, Setpoint):
            step, x = sp.step, sp.x
        elif isinstance(sp, dict):
            step, x = sp["step"], sp["x"]
        else:
            step, x = sp
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (n,) or not np.all(np.isfinite(x)):
            raise ValueError(f"setpoint {x.tolist()} at step {step} is not {n} finite numbers")
        table.append((int(step), x))
    if not table or min(step for step, _ in table) != 0:
        raise ValueError("setpoints must include one at step 0")
    table.sort(key=lambda item: item[0])

    def at(k):
        current = table[0][1]
        for step, x in table:
            if step <= k:
                current = x
        return current
    return at


def _verb(part, name: str, old: str):
    """The part's ``step`` method, or its pre-protocol verb (``control``, ``update``, ``solve``)."""
    method = getattr(part, "step", None) or getattr(part, old, None)
    if method is None:
        raise TypeError(f"the {name} {type(part).__name__} has no step() method")
    return method


def simulate(model: Model, controller, estimator, reference, x0, setpoints, true_parameter,
             steps: int, initial_estimate=None, estimator_start: int | None = 1,
             noise_std=None, noise_seed: int = 0, measurement=None) -> ClosedLoopResult:
    """Run the adaptive closed loop from its parts.

    Each step measures the state (with optional noise), updates the estimate
    (from ``estimator_start`` on), computes the reference for the setpoint in
    force, the control, and moves the plant with the true parameter. The parts
    are reset first.

    Parameters
    ----------
    model : Model
        The plant (simulated with ``true_parameter``).
    controller : Controller
        ``step(x, x_ref, u_ref, r_hat)`` returning ``u``, ``distance``,
        ``saturated``, ``fallback`` (and optionally ``outside_box``), e.g.
        :class:`~ccm_casadi.geodesic.GeodesicController`.
    estimator : Estimator or None
        ``step(states, inputs, previous_estimate)`` returning ``success`` and
        ``estimate``, e.g. :class:`~ccm_casadi.mhe.MovingHorizonEstimator`;
        None or :class:`~ccm_casadi.mhe.HeldEstimate` holds the initial estimate.
    reference : Reference
        ``step(x_sp, estimate)`` returning ``success``, ``x_ref`` and
        ``u_ref``, e.g. :class:`~ccm_casadi.reference.ReferenceGenerator`.
    x0 : array_like, shape (n,)
        Initial state of the plant.
    setpoints : array_like or sequence
        One setpoint ``(n,)`` for the whole run, or a sequence of
        :class:`~ccm_casadi.scenario.Setpoint`, ``(step, x)`` pairs or
        ``{"step", "x"}`` dicts, one of them at step 0.
    true_parameter : array_like, shape (l,)
        ``r`` of the simulated plant.
    steps : int
        Number of steps ``K``.
    initial_estimate : array_like, shape (l,), optional
        ``r̂`` before the estimator runs; default the centre of the parameter box.
    estimator_start : int or None
        First step at which the estimator is called (never before step 1,
        which has the first input); None never calls it.
    noise_std : array_like, shape (n,), optional
        Standard deviation of the measurement noise per state (default none).
    noise_seed : int
        Seed of the measurement noise.
    measurement : callable, optional
        ``measurement(k, y) -> y`` applied to each (noisy) measurement, e.g. to
        model a sensor fault. A measurement that is not finite is not used: the
        previous input is held for that step and the step is counted in
        ``measurement_invalid``.

    Returns
    -------
    ClosedLoopResult

    Raises
    ------
    ConfigError
        If ``steps`` or ``estimator_start`` is not a valid step count, or a
        vector argument has the wrong size or a non-finite entry.
    """
    _check_run(model, x0, true_parameter, steps, initial_estimate, estimator_start, noise_std)
    n, K = model.n, int(steps)
    estimator = HeldEstimate(model) if estimator is None else estimator
    parts = (_verb(controller, "controller", "control"),
             _verb(estimator, "estimator", "update"), _verb(reference, "reference", "solve"))
    for part in (estimator, reference, controller):
        if hasattr(part, "reset"):
            part.reset()  # a prebuilt estimator may hold the arrival cost of a previous run
    setpoint_at = _setpoint_schedule(setpoints, n)
    rng = np.random.default_rng(noise_seed)
    noise = np.zeros(n) if noise_std is None else np.asarray(noise_std, float)
    r_true = np.asarray(true_parameter, float).reshape(-1)
    r_hat = (model.parameter_box.mean(axis=1) if initial_estimate is None
             else np.asarray(initial_estimate, dtype=float).reshape(-1).copy())
    log = _Log.empty(model, K)
    log.x[0] = np.asarray(x0, float).reshape(-1)
    last_ref = None
    for k in range(K):
        log.y[k] = log.x[k] + noise * rng.standard_normal(n)
        if measurement is not None:
            log.y[k] = measurement(k, log.y[k].copy())
        run_estimator = estimator_start is not None and k >= max(estimator_start, 1)
        r_hat, last_ref = _step(model, parts, log, k, r_hat, last_ref, setpoint_at(k),
                                run_estimator)
        log.x[k + 1] = np.array(model.step(log.x[k], log.u[k], r_true)).ravel()
    log.y[K] = log.x[K] + noise * rng.standard_normal(n)
    held = isinstance(estimator, HeldEstimate) or estimator_start is None
    return log.result(r_true, estimator_on=not held)


def _check_run(model, x0, true_parameter, steps, initial_estimate, estimator_start,
               noise_std) -> None:
    """:func:`simulate`'s arguments, each named when it is wrong (nothing is broadcast)."""
    if not (is_integer(steps) and steps >= 1):
        raise ConfigError(f"steps must be an integer ≥ 1, got {steps!r}")
    if estimator_start is not None and not (is_integer(estimator_start) and estimator_start >= 0):
        raise ConfigError(f"estimator_start must be an integer ≥ 0 or None, got "
                          f"{estimator_start!r}")
    vectors = [("x0", x0, model.n), ("true_parameter", true_parameter, model.l),
               ("initial_estimate", initial_estimate, model.l), ("noise_std", noise_std, model.n)]
    for name, value, size in vectors:
        if value is None and name in ("initial_estimate", "noise_std"):
            continue
        try:
            v = np.asarray(value, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise ConfigError(f"{name} must be {size} numbers, got {value!r}") from None
        if v.shape != (size,) or not np.all(np.isfinite(v)):
            raise ConfigError(f"{name} must be {size} finite numbers, got {v.tolist()}")
        if name == "noise_std" and np.any(v < 0):
            raise ConfigError(f"noise_std must be non-negative, got {v.tolist()}")


def _step(model, parts, log, k, r_hat, last_ref, x_sp, run_estimator):
    """One step of the loop, written into ``log``; returns ``(r_hat, last_ref)``."""
    control, estimate, reference = parts
    y, flags, timing = log.y, log.flags, log.timing
    t0 = time.perf_counter()
    if not np.all(np.isfinite(y[k])):
        # a sensor fault: nothing to estimate or control from; hold the last input
        flags["measurement_invalid"][k] = True
        log.estimate[k] = r_hat
        if last_ref is not None:
            log.x_ref[k], log.u_ref[k] = last_ref.x_ref, last_ref.u_ref
        else:  # no reference yet: none is logged (the log's zeros could lie outside the box)
            log.x_ref[k], log.u_ref[k] = np.nan, np.nan
        log.u[k] = log.u[k - 1] if k > 0 else model.input_box.mean(axis=1)
        log.distance[k] = np.nan
        return r_hat, last_ref
    if run_estimator:
        t = time.perf_counter()
        res = estimate(y[:k + 1], log.u[:k], r_hat)
        timing["mhe"][k] = 1e3 * (time.perf_counter() - t)
        if res.success and np.all(np.isfinite(res.estimate)):
            r_hat = np.asarray(res.estimate, dtype=float)
        else:
            flags["estimator_failed"][k] = True
    log.estimate[k] = r_hat
    t = time.perf_counter()
    ref = reference(x_sp, r_hat)
    timing["reference"][k] = 1e3 * (time.perf_counter() - t)
    if ref.success:
        last_ref = ref
    else:
        flags["reference_failed"][k] = True
        if last_ref is None:  # no feasible reference yet: hold the measured state
            last_ref = _hold(y[k], model)
    log.x_ref[k], log.u_ref[k] = last_ref.x_ref, last_ref.u_ref
    t = time.perf_counter()
    ctrl = control(y[k], log.x_ref[k], log.u_ref[k], r_hat)
    timing["geodesic"][k] = 1e3 * (time.perf_counter() - t)
    timing["control_step"][k] = 1e3 * (time.perf_counter() - t0)
    log.u[k] = ctrl.u
    log.distance[k] = ctrl.distance
    flags["saturated"][k] = bool(ctrl.saturated)
    flags["geodesic_fallback"][k] = bool(ctrl.fallback)
    flags["outside_box"][k] = bool(getattr(ctrl, "outside_box", False))
    return r_hat, last_ref


@dataclass
class _Log(_Trajectory):
    """The arrays a run fills step by step."""

    flags: dict
    timing: dict

    @classmethod
    def empty(cls, model, K):
        n, m, l = model.n, model.m, model.l
        return cls(x=np.zeros((K + 1, n)), y=np.zeros((K + 1, n)), x_ref=np.zeros((K, n)),
                   u_ref=np.zeros((K, m)), u=np.zeros((K, m)), estimate=np.zeros((K, l)),
                   distance=np.zeros(K), flags={k: np.zeros(K, dtype=bool) for k in _FAULTS},
                   timing={k: np.full(K, np.nan)
                           for k in ("geodesic", "mhe", "reference", "control_step")})

    def result(self, true_parameter, estimator_on):
        K = self.u.shape[0]
        dist = self.distance
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(dist[:-1] > 0, dist[1:] / dist[:-1], np.nan)
        y = self.y
        if K and np.any(self.flags["measurement_invalid"]):
            y = np.where(np.isfinite(y), y, np.nan)
        return ClosedLoopResult(x=self.x, y=y, x_ref=self.x_ref, u_ref=self.u_ref, u=self.u,
                                estimate=self.estimate, distance=dist, ratio=ratio,
                                timing_ms=self.timing, true_parameter=true_parameter,
                                estimator_on=estimator_on, **self.flags)


def step_timings(result: ClosedLoopResult) -> dict:
    """Median and 90th percentile wall time of each part of a run's steps, in ms.

    Parameters
    ----------
    result : ClosedLoopResult
        A run of :func:`simulate`.

    Returns
    -------
    dict
        ``{part: {"median": ms, "p90": ms, "steps": count}}`` for ``"mhe"``
        (the estimator), ``"reference"``, ``"geodesic"`` (geodesic + control)
        and ``"control_step"`` (the whole online step: all three and the
        loop's bookkeeping); a part never timed has NaN figures and 0 steps.
    """
    out = {}
    for part in ("mhe", "reference", "geodesic", "control_step"):
        t = np.asarray(result.timing_ms.get(part, []), dtype=float)
        t = t[np.isfinite(t)]
        out[part] = {"median": float(np.median(t)) if t.size else float("nan"),
                     "p90": float(np.percentile(t, 90)) if t.size else float("nan"),
                     "steps": int(t.size)}
    return out


@dataclass
class _Held:
    x_ref: np.ndarray
    u_ref: np.ndarray


def _hold(x, model):
    """A stand-in reference when none was ever feasible: the state itself, mid input."""
    return _Held(np.asarray(x, float).copy(), model.input_box.mean(axis=1))
