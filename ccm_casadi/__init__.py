"""ccm_casadi: adaptive contraction-based control of uncertain nonlinear processes.

A plant ``x+ = f(r, x) + g(r, x) u`` is written once in CasADi symbols
(:mod:`ccm_casadi.model`); a parameter-dependent metric ``M(x, r)`` and
differential gain ``K(x, r)`` are learned offline with IPOPT
(:mod:`ccm_casadi.training`), kept as a :class:`TrainedPair`
(:mod:`ccm_casadi.pair`) and certified over the continuous domain
(:mod:`ccm_casadi.verify`, :mod:`ccm_casadi.continuous_certificate`); online,
a moving-horizon estimator (:mod:`ccm_casadi.mhe`), a reference generator
(:mod:`ccm_casadi.reference`) and a geodesic controller
(:mod:`ccm_casadi.geodesic`) close the loop (:func:`simulate`,
:mod:`ccm_casadi.closed_loop`; the parts' interfaces are in
:mod:`ccm_casadi.protocols`).

The workflow's names are importable from the package itself
(``from ccm_casadi import TrainedPair, GeodesicController, simulate``); all
but the errors and the model are loaded on first use, so ``import ccm_casadi``
stays fast.
"""

from importlib import import_module

from .errors import (
    BuildError,
    CacheError,
    CcmError,
    ConfigError,
    ModelError,
    ScenarioError,
    SolverError,
    VerificationError,
)
from .model import Model, load_model

__version__ = "0.1.0"

# name -> module (relative) that defines it, imported on first access
_LAZY = {
    "MetricNetwork": "network",
    "TrainingSettings": "training", "TrainingResult": "training", "train": "training",
    "TrainedPair": "pair",
    "GeodesicController": "geodesic", "GeodesicSettings": "geodesic",
    "GeodesicResult": "geodesic",
    "MovingHorizonEstimator": "mhe", "MheSettings": "mhe", "HeldEstimate": "mhe",
    "EstimateResult": "mhe",
    "ReferenceGenerator": "reference", "ReferenceSettings": "reference",
    "ReferenceResult": "reference",
    "Controller": "protocols", "Estimator": "protocols", "Reference": "protocols",
    "StepResult": "protocols",
    "SolverStats": "solvers",
    "simulate": "closed_loop", "simulate_scenario": "closed_loop",
    "step_timings": "closed_loop", "ClosedLoopResult": "closed_loop",
    "Scenario": "scenario", "load_scenario": "scenario",
    "certify": "certificate",
    "VerificationSettings": "continuous_certificate",
    "certify_continuous": "continuous_certificate",
}

__all__ = ["CcmError", "ScenarioError", "ModelError", "SolverError", "CacheError",
           "ConfigError", "BuildError", "VerificationError", "Model", "load_model",
           *_LAZY, "__version__"]


def __getattr__(name: str):
    """Import a workflow name's module on first use (PEP 562).

    Parameters
    ----------
    name : str
        The attribute asked for.

    Returns
    -------
    object
        The name from its module.

    Raises
    ------
    AttributeError
        If the package has no such name.
    """
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'ccm_casadi' has no attribute {name!r}")
    value = getattr(import_module(f".{module}", __name__), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__():
    """The package's names, the lazy ones included.

    Returns
    -------
    list of str
    """
    return sorted(set(globals()) | set(_LAZY))
