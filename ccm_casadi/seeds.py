"""Several training seeds at once, and the pair the falsifier ranks best.

Training a network is chaotic: the same loss from another seed, or the same
seed on another machine (rounding), ends in another local minimum, and some
minima contract far worse than others next to the face ``x+ ∈ ∂X`` that no
grid samples. Rather than trusting one seed, the run trains every seed of
``[design] seeds`` (one Dask task each, :mod:`ccm_casadi.engine`), judges each
pair by the worst rate the falsifier (:mod:`ccm_casadi.falsify`) finds on the
continuous nominal domain (an upper bound of its true minimum, hence of
anything a verifier can prove for it), and keeps the best of those whose
design rate the verifier proved when their training stopped (all of them
when none was proved); the run's verifier
then runs on that pair only. Ties go to the better robust rate, then to the
lower seed, so the choice is deterministic. Each candidate's training asks the
verifier whether its design rate is proved before it stops
(:class:`ccm_casadi.continuous_certificate.VerifierCounterexamples`, in the
task's own process: a task does not start a cluster).
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

__all__ = ["train_candidate", "choose", "falsified_rates", "proved_in_training"]


def train_candidate(model_path: str, network, settings, seed: int, starts: int = 48) -> dict:
    """Train one seed's pair and find its worst nominal and robust rates (a Dask task).

    Parameters
    ----------
    model_path : str
        The plant file (:func:`ccm_casadi.model.load_model`); loaded in the task.
    network : MetricNetwork
        The architecture.
    settings : TrainingSettings
        The scenario's training settings; ``seed`` is replaced by ``seed``.
    seed : int
        The candidate seed (initial weights, check points, falsifier starts).
    starts : int
        Random falsifier starts per domain (the box vertices are added).

    Returns
    -------
    dict
        ``seed``, ``weights`` (list), ``log`` (the training log as the run
        writes it), ``falsified_nominal``, ``falsified_robust`` and ``seconds``.
    """
    from .continuous_certificate import VerifierCounterexamples
    from .falsify import FalsifierCounterexamples
    from .model import load_model
    from .training import train

    t0 = time.perf_counter()
    model = load_model(model_path)
    tset = replace(settings, seed=int(seed))
    counter = FalsifierCounterexamples.for_training(model, network, tset, seed)
    verifier = VerifierCounterexamples.for_training(model, network, tset)   # in this process
    result = train(model, network, tset, counterexamples=counter, verifier=verifier)
    weights = np.asarray(result.weights, dtype=float)
    out = {"seed": int(seed), "weights": weights.tolist(),
           "log": dict(result.log(), falsifier=counter.log,
                       verifier=[] if verifier is None else verifier.log)}
    worst = (falsified_rates(model, network, weights, seed, starts)
             if np.all(np.isfinite(weights)) else {})
    out["falsified_nominal"] = worst.get("nominal", -np.inf)
    out["falsified_robust"] = worst.get("robust", -np.inf)
    out["seconds"] = time.perf_counter() - t0
    return out


def falsified_rates(model, network, weights, seed: int = 0, starts: int = 48) -> dict:
    """The worst nominal and robust rates the falsifier finds for a pair (sampled).

    Parameters
    ----------
    model : Model
        The plant.
    network : MetricNetwork
        The architecture.
    weights : array_like
        The pair's flat weights.
    seed : int
        Seed of the random starts (the box vertices are added).
    starts : int
        Random starts per domain.

    Returns
    -------
    dict
        ``{"nominal": float, "robust": float}``: upper bounds of the true minima.
    """
    from .continuous_certificate import VerificationSettings, falsifier_starts
    from .falsify import Falsifier
    from .verify import rate_problem

    weights = np.asarray(weights, dtype=float)
    metric = network.casadi_function(weights)
    settings = VerificationSettings(seed=seed, falsifier_starts=starts)
    worst = {}
    for robust in (False, True):
        problem = rate_problem(model, metric, robust=robust, network=network, weights=weights)
        found = Falsifier(model, metric, robust=robust).search(
            falsifier_starts(problem, settings), problem)
        worst["robust" if robust else "nominal"] = float(found.worst_rate)
    return worst


def proved_in_training(candidate: dict) -> bool:
    """Whether the verifier proved the design rate when the candidate's training stopped.

    Parameters
    ----------
    candidate : dict
        A result of :func:`train_candidate`.

    Returns
    -------
    bool
        The last answer of its training's verifier (False when it was never asked).
    """
    asked = (candidate.get("log") or {}).get("verifier") or []
    return bool(asked) and bool(asked[-1].get("proved"))


def choose(candidates: list) -> dict:
    """The candidate to keep: proved first, then the largest falsified rates, then the seed.

    A candidate whose design rate the verifier proved when its training stopped
    (:func:`proved_in_training`, a sound fact) ranks before any that it did not;
    among equals, the largest falsified nominal rate, then robust, then the
    lowest seed.

    Parameters
    ----------
    candidates : list of dict
        Results of :func:`train_candidate`.

    Returns
    -------
    dict
        The chosen candidate.
    """
    def rank(c):
        nominal = c["falsified_nominal"] if np.isfinite(c["falsified_nominal"]) else -np.inf
        robust = c["falsified_robust"] if np.isfinite(c["falsified_robust"]) else -np.inf
        return (not proved_in_training(c), -nominal, -robust, c["seed"])
    return min(candidates, key=rank)
