"""The certificate of a pair over the continuous domain: verified bounds and falsified points.

For a metric ``(M, K)`` this runs, for the nominal domain (``r̂ = r``) and
for the robust domain of Proposition 1 (``r̂`` independent of ``r``):

* :func:`ccm_casadi.verify.verify`, branch and bound for a **verified** lower
  bound of the contraction rate (sound over the continuous boxes), and
* :class:`ccm_casadi.falsify.Falsifier`, a multi-start local search for the
  worst rate at a concrete point (a **sampled** upper bound), started from the
  verifier's worst box, from given points (e.g. a grid's worst) and from
  seeded random points.

Both figures and the gap between them are returned. A falsified point below
the verified bound would mean a bug in the verifier; it is reported as
``consistent = False`` and never hidden.

:class:`VerifierCounterexamples` puts the same verifier into training
(Algorithm 1's refinement): where the design rate is not yet proved, the
frontier's lowest boxes become training points.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import casadi as ca
import numpy as np

from .errors import ConfigError
from .falsify import Falsifier
from .interval import lower_text, upper_text
from .model import Model
from .verify import centre_rates, rate_problem, verify

__all__ = ["VerificationSettings", "VerifierCounterexamples", "certify_continuous",
           "falsifier_starts"]


@dataclass(frozen=True)
class VerificationSettings:
    """Budgets of the continuous certificate.

    Parameters
    ----------
    tol : float
        Branch and bound stops when every box's bound is within ``tol`` of the
        worst rate seen.
    max_boxes : int
        Box budget of the nominal domain.
    robust_max_boxes : int
        Box budget of the robust domain (two more dimensions).
    batch : int
        Boxes split per round.
    chunk : int
        Boxes per task (fixed, so results do not depend on the workers).
    falsifier_starts : int
        Random starts of the falsifier per domain (plus the given points).
    seed : int
        Seed of the random starts.
    robust : bool
        Also certify the robust domain.
    """

    tol: float = 5e-3
    max_boxes: int = 3_000_000
    robust_max_boxes: int = 3_000_000
    batch: int = 16384
    chunk: int = 2048
    falsifier_starts: int = 48
    seed: int = 0
    robust: bool = True

    def __post_init__(self):
        if not (np.isfinite(self.tol) and self.tol > 0):
            raise ConfigError(f"tol must be a positive number, got {self.tol}")
        for name in ("max_boxes", "robust_max_boxes", "batch", "chunk"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"{name} must be a positive integer, got {getattr(self, name)}")
        if int(self.falsifier_starts) < 0:
            raise ConfigError(f"falsifier_starts must be ≥ 0, got {self.falsifier_starts}")


def _as_z(point: dict, robust: bool) -> np.ndarray:
    parts = [point["x"], point["u"], point["r"]] + ([point["r_hat"]] if robust else [])
    return np.concatenate([np.asarray(p, float) for p in parts])


def falsifier_starts(problem, settings: VerificationSettings, starts=None) -> np.ndarray:
    """The falsifier's start points on a domain, as the certificate seeds them.

    Parameters
    ----------
    problem : RateProblem
        The domain (:func:`ccm_casadi.verify.rate_problem`).
    settings : VerificationSettings
        Gives ``falsifier_starts`` random points, seeded by ``seed`` (+1 on the
        robust domain).
    starts : array_like, optional
        Further points (rows of the domain's coordinates; extra columns are dropped).

    Returns
    -------
    ndarray
        The random points, then ``starts``.
    """
    D = problem.domain_box
    rng = np.random.default_rng(settings.seed + (1 if problem.robust else 0))
    seeds = [rng.uniform(D[:, 0], D[:, 1], (settings.falsifier_starts, D.shape[0]))]
    if starts is not None and len(starts):
        seeds.append(np.atleast_2d(np.asarray(starts, float))[:, :D.shape[0]])
    return np.vstack(seeds)


def _domain(model: Model, metric: ca.Function, robust: bool, settings: VerificationSettings,
            network, weights, starts, client, progress) -> dict:
    problem = rate_problem(model, metric, robust=robust, network=network, weights=weights)
    budget = settings.robust_max_boxes if robust else settings.max_boxes
    falsifier = Falsifier(model, metric, robust=robust)
    found = falsifier.search(falsifier_starts(problem, settings, starts), problem)
    upper = (found.worst_rate, found.points[0]) if found.rates.size else None
    res = verify(problem, tol=settings.tol, max_boxes=budget, batch=settings.batch,
                 chunk=settings.chunk, client=client, progress=progress, upper=upper)
    if res.worst_point:   # and once more from the verifier's worst box
        again = falsifier.search(_as_z(res.worst_point, robust)[None], problem)
        if again.worst_rate < found.worst_rate:
            found = again
    if found.worst_rate < res.falsified_worst:
        worst, point = found.worst_rate, found.worst_point
    else:
        worst, point = res.falsified_worst, res.worst_point
    block = res.as_dict()
    block.update({"falsified_worst": float(worst), "worst_point": point,
                  "gap": float(worst - res.verified_beta),
                  "consistent": bool(res.verified_beta <= worst),
                  "falsifier": {"starts": found.starts, "worst_rate": found.worst_rate,
                                "seconds": found.seconds},
                  "boxes_per_second": res.boxes / res.seconds if res.seconds > 0 else None})
    return block


def _depends_on_parameter(metric: ca.Function) -> bool:
    """Whether ``M`` or ``K`` depends on ``r`` (structurally, in CasADi's graph)."""
    f = metric if metric.is_a("SXFunction") else metric.expand()
    x, r = f.sx_in(0), f.sx_in(1)
    outs = ca.vertcat(*[ca.vec(o) for o in f.call([x, r])])
    return ca.jacobian(outs, r).nnz() > 0


def certify_continuous(model: Model, metric: ca.Function, *, network=None, weights=None,
                       settings: VerificationSettings | None = None, starts=None,
                       robust_starts=None, client=None, progress=None) -> dict:
    """Verified and falsified rates of a pair over the continuous domain, nominal and robust.

    Parameters
    ----------
    model : Model
        The plant.
    metric : casadi.Function
        ``(x, r) -> (M, K)``.
    network : MetricNetwork, optional
        When the metric is this network, with ``weights``: faster, same bounds.
    weights : array_like, optional
        The network's weights.
    settings : VerificationSettings, optional
        Budgets.
    starts, robust_starts : array_like, optional
        Extra falsifier starts ``(x, u, r)`` and ``(x, u, r, r̂)`` (e.g. grid worst points).
    client : dask.distributed.Client, optional
        Cluster for the boxes (this process when None).
    progress : callable, optional
        Receives progress lines.

    Returns
    -------
    dict
        ``verified_beta``, ``verified_beta_relaxed``, ``falsified_worst``,
        ``falsified_worst_relaxed`` with their points, ``boxes``,
        ``evaluations``, ``seconds``, and the details per domain under
        ``nominal`` and ``robust``.
    """
    s = settings or VerificationSettings()
    say = progress or (lambda line: None)
    say("  verifying the nominal rate over the continuous domain (branch and bound)")
    nominal = _domain(model, metric, False, s, network, weights, starts, client, progress)
    say(f"    verified β ≥ {lower_text(nominal['verified_beta'])}; worst point found "
        f"{upper_text(nominal['falsified_worst'])} ({nominal['boxes']} boxes, "
        f"{nominal['seconds']:.0f} s, {nominal['stopped']})")
    out = {"verified_beta": nominal["verified_beta"],
           "falsified_worst": nominal["falsified_worst"],
           "falsified_point": nominal["worst_point"], "nominal": nominal,
           "settings": asdict(s)}
    robust = None
    if s.robust and not _depends_on_parameter(metric):
        say("  the metric does not depend on r̂, so its robust rate is its nominal rate")
        robust = dict(nominal, equal_to_nominal=True, robust=True, boxes=0, seconds=0.0,
                      falsifier={"starts": 0, "worst_rate": nominal["falsified_worst"],
                                 "seconds": 0.0})
        out.update({"verified_beta_relaxed": robust["verified_beta"],
                    "falsified_worst_relaxed": robust["falsified_worst"],
                    "falsified_point_relaxed": robust["worst_point"], "robust": robust})
    elif s.robust:
        say("  verifying the robust rate β_ℓ (Proposition 1: r̂ and r independent)")
        robust = _domain(model, metric, True, s, network, weights, robust_starts, client,
                         progress)
        say(f"    verified β_ℓ ≥ {lower_text(robust['verified_beta'])}; worst point found "
            f"{upper_text(robust['falsified_worst'])} ({robust['boxes']} boxes, "
            f"{robust['seconds']:.0f} s, {robust['stopped']})")
        out.update({"verified_beta_relaxed": robust["verified_beta"],
                    "falsified_worst_relaxed": robust["falsified_worst"],
                    "falsified_point_relaxed": robust["worst_point"], "robust": robust})
    blocks = [b for b in (nominal, robust) if b is not None]
    out["boxes"] = int(sum(b["boxes"] for b in blocks))
    out["evaluations"] = out["boxes"] + int(sum(b["falsifier"]["starts"] for b in blocks))
    out["seconds"] = float(sum(b["seconds"] + b["falsifier"]["seconds"] for b in blocks))
    out["consistent"] = all(b["consistent"] for b in blocks)
    return out


class VerifierCounterexamples:
    """Training points where the verifier cannot yet prove the design rate ``β``.

    The ``verifier`` callable of :func:`ccm_casadi.training.train`, which asks
    it only of a pair that has converged on its training and check points.
    Each call bounds the pair's nominal rate over the continuous domain
    (:func:`ccm_casadi.verify.verify` with ``target=β``) and

    * returns no point when ``β`` is proved (training stops there), otherwise
    * returns the centres of the frontier's ``points`` lowest boxes (those
      whose successor stays in ``X``) and the worst point seen, each with the
      rate it must reach. A box with bound ``ℓ < β`` and centre rate ``c``
      lacks ``β − ℓ``: at the same slack ``c − ℓ`` it is proved once its
      centre contracts at ``c + (β − ℓ)``. That is asked, with the step
      ``β − ℓ`` kept within ``[margin, 4 margin]`` (the upper end also where
      nothing was proved, ``ℓ = −∞``), and never less than ``β + margin``.
      So every point asks more than the pair gives there: a point the pair
      already satisfies would leave the next solve nothing to do (measured:
      points asked at ``β + margin`` were all met, and the verifier gave the
      same answer again).

    The points only steer training; the certificate is the verifier's own run
    on the final pair. Every call is logged in ``log``.

    Parameters
    ----------
    model : Model
        The plant.
    network : MetricNetwork
        The architecture being trained.
    beta : float
        The design rate to prove.
    max_boxes : int
        Box budget of each call.
    margin : float
        ``beta_margin`` of the training.
    points : int
        Lowest boxes whose centres are returned.
    settings : VerificationSettings, optional
        Gives ``batch`` and ``chunk`` (its budgets are not used).
    client : dask.distributed.Client, optional
        Cluster for the boxes (this process when None).
    progress : callable, optional
        Receives a line per call.
    """

    def __init__(self, model: Model, network, beta: float, *, max_boxes: int = 1_000_000,
                 margin: float = 0.005, points: int = 256,
                 settings: VerificationSettings | None = None, client=None, progress=None):
        self.model, self.network, self.beta = model, network, float(beta)
        self.max_boxes, self.margin, self.points = int(max_boxes), float(margin), int(points)
        self.settings = settings or VerificationSettings()
        self.client, self.say = client, progress or (lambda line: None)
        self.log = []

    @classmethod
    def for_training(cls, model: Model, network, settings, client=None,
                     progress=None) -> "VerifierCounterexamples | None":
        """The verifier a training with ``settings`` asks (None when ``verifier_boxes`` is 0).

        Parameters
        ----------
        model : Model
            The plant.
        network : MetricNetwork
            The architecture being trained.
        settings : TrainingSettings
            Gives ``beta``, ``beta_margin`` and ``verifier_boxes``.
        client : dask.distributed.Client, optional
            Cluster for the boxes.
        progress : callable, optional
            Receives a line per call.

        Returns
        -------
        VerifierCounterexamples or None
        """
        s = settings.resolved(model)
        if s.verifier_boxes == 0:
            return None
        return cls(model, network, s.beta, max_boxes=s.verifier_boxes, margin=s.beta_margin,
                   client=client, progress=progress)

    def __call__(self, weights, round_index: int) -> np.ndarray:
        """Points ``(x, u, r, r, rate)`` where ``β`` is not proved; none once it is.

        Parameters
        ----------
        weights : ndarray
            The pair's current weights.
        round_index : int
            The training round just solved.

        Returns
        -------
        ndarray, shape (k, n + m + 2 l + 1)
        """
        n, m, l = self.model.n, self.model.m, self.model.l
        t0 = time.perf_counter()
        metric = self.network.casadi_function(weights)
        problem = rate_problem(self.model, metric, network=self.network, weights=weights)
        res = verify(problem, target=self.beta, max_boxes=self.max_boxes,
                     batch=self.settings.batch, chunk=self.settings.chunk, client=self.client,
                     keep_lowest=self.points)
        rows = np.zeros((0, n + m + 2 * l + 1))
        if not res.proved:
            rows = self._rows(problem, res)
        self.log.append({"round": int(round_index), "proved": bool(res.proved),
                         "verified_beta": res.verified_beta,
                         "falsified_worst": res.falsified_worst, "boxes": res.boxes,
                         "stopped": res.stopped, "added": int(rows.shape[0]),
                         "seconds": time.perf_counter() - t0})
        self.say(f"  verifier after round {round_index}: β = {self.beta} "
                 + (f"proved in {res.boxes} boxes" if res.proved else
                    f"not proved (bound {lower_text(res.verified_beta)}, worst point "
                    f"{res.falsified_worst:.4f}, {res.boxes} boxes, {res.stopped}); "
                    f"{rows.shape[0]} points added")
                 + f" ({time.perf_counter() - t0:.0f} s)")
        return rows

    def _rows(self, problem, res) -> np.ndarray:
        """The lowest boxes' centres and the worst point, with the rates they must reach."""
        low = res.lowest
        Z = 0.5 * (low["lo"] + low["hi"]) if low else np.zeros((0, problem.domain_box.shape[0]))
        lower = low["lower"] if low else np.zeros(0)
        if res.worst_point:
            Z = np.vstack([_as_z(res.worst_point, False)[None], Z])
            lower = np.concatenate([[res.falsified_worst], lower])
        rates = centre_rates(problem, Z)
        keep = np.isfinite(rates)             # NaN: the successor leaves X
        Z, rates, lower = Z[keep], rates[keep], lower[keep]
        step = np.clip(self.beta - lower, self.margin, 4 * self.margin)   # ℓ = −∞: 4 margin
        need = np.minimum(np.maximum(rates + step, self.beta + self.margin), 0.999)
        _, first = np.unique(np.round(Z, 12), axis=0, return_index=True)
        first = np.sort(first)
        n, m, l = problem.n, problem.m, problem.l
        Z, need = Z[first], need[first]
        return np.hstack([Z, Z[:, n + m:n + m + l], need[:, None]])
