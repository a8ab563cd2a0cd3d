"""ccm_casadi: adaptive contraction-based control of uncertain nonlinear processes.

A plant ``x+ = f(r, x) + g(r, x) u`` is written once in CasADi symbols
(:mod:`ccm_casadi.model`); a parameter-dependent metric ``M(x, r)`` and
differential gain ``K(x, r)`` are learned offline with IPOPT
(:mod:`ccm_casadi.training`) and certified on points training never saw
(:mod:`ccm_casadi.certificate`); online, a moving-horizon estimator
(:mod:`ccm_casadi.mhe`), a reference generator (:mod:`ccm_casadi.reference`)
and a geodesic controller (:mod:`ccm_casadi.geodesic`) close the loop
(:mod:`ccm_casadi.closed_loop`).
"""

from .errors import CacheError, CcmError, ModelError, ScenarioError, SolverError
from .model import Model, load_model

__version__ = "0.1.0"

__all__ = ["CcmError", "ScenarioError", "ModelError", "SolverError", "CacheError",
           "Model", "load_model", "__version__"]
