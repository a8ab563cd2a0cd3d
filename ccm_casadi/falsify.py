"""The falsifier: a local search for the worst rate (an upper bound, and counterexamples).

The rate at ``z = (x, u, r[, r̂])`` is ``ρ(z) = 1 − max_v vᵀ S(z) v`` over
``vᵀ M(x, r̂) v = 1``, with ``S = Φᵀ M(x+, r̂) Φ``. So the worst rate is the
smooth problem

    min_{z, v}  1 − vᵀ S(z) v   s.t.  vᵀ M(z) v = 1,  z in its box,  x+(z) ∈ X,

built once on the composed CasADi graph (the plant's exact Jacobians and the
metric Function) and solved by IPOPT from several starts. Every point it
returns is re-evaluated in floating point
(:func:`ccm_casadi.verify.centre_rates`) and kept only if its successor lies
in ``X``: the result is a *sampled* figure, an upper bound of the minimum,
never a certificate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from .model import Model
from .solvers import ipopt_options
from .verify import RateProblem, _point_dict, centre_rates

__all__ = ["FalsifierResult", "Falsifier"]


@dataclass
class FalsifierResult:
    """Outcome of :meth:`Falsifier.search`.

    Attributes
    ----------
    worst_rate : float
        Smallest rate found at a domain point (``inf`` when none was found).
    worst_point : dict
        That point (``x``, ``u``, ``r`` and, robust, ``r_hat``).
    points : ndarray, shape (k, d)
        Every local minimum found inside the domain, worst first.
    rates : ndarray, shape (k,)
        Their rates.
    starts : int
        Number of starts.
    seconds : float
        Wall time.
    """

    worst_rate: float
    worst_point: dict
    points: np.ndarray
    rates: np.ndarray
    starts: int
    seconds: float


class Falsifier:
    """Multi-start IPOPT search for the worst rate (built once, re-solved per start).

    Parameters
    ----------
    model : Model
        The plant.
    metric : casadi.Function, optional
        ``(x, r) -> (M, K)`` (or give ``network``).
    robust : bool
        Search the robust domain (``r̂`` independent of ``r``).
    max_iter : int
        IPOPT iterations per start.
    network : MetricNetwork, optional
        Search the pair of this network; its weights are a parameter of the
        NLP, given to :meth:`search` (training re-solves it every round).
    """

    def __init__(self, model: Model, metric: ca.Function | None = None, robust: bool = False,
                 max_iter: int = 150, network=None):
        self.model, self.robust = model, bool(robust)
        self.network, self.weights = network, None
        n, m, l = model.n, model.m, model.l
        z = ca.SX.sym("z", n + m + l + (l if robust else 0))
        v = ca.SX.sym("v", n)
        x, u, r = z[:n], z[n:n + m], z[n + m:n + m + l]
        q = z[n + m + l:] if robust else r
        xn, A, B = model.linearisation(x, u, r)
        if network is not None:   # the weights are a parameter: built once, re-solved per θ
            theta = ca.SX.sym("theta", network.n_weights)
            M0, K = network.symbolic(theta, x, q)
            M1, _ = network.symbolic(theta, xn, q)
        else:
            theta = ca.SX.sym("theta", 0)
            M0, K = metric(x, q)
            M1, _ = metric(xn, q)
        Phi = A + ca.mtimes(B, K)
        S = ca.mtimes([Phi.T, M1, Phi])
        nlp = {"x": ca.vertcat(z, v), "p": theta, "f": 1 - ca.bilin(S, v, v),
               "g": ca.vertcat(ca.bilin(M0, v, v) - 1, xn)}
        opts = ipopt_options(tol=1e-9, max_iter=int(max_iter),
                             extra={"bound_relax_factor": 0.0})
        self.solver = ca.nlpsol("falsifier", "ipopt", nlp, opts)
        parts = [model.state_box, model.input_box, model.parameter_box]
        if robust:
            parts.append(model.parameter_box)
        self.box = np.vstack(parts)
        self.lbg = np.concatenate([[0.0], model.state_box[:, 0]])
        self.ubg = np.concatenate([[0.0], model.state_box[:, 1]])
        self._metric = metric

    def _start_direction(self, z0):
        """The top generalised eigenvector at ``z0``, scaled to ``vᵀ M v = 1``."""
        n, m, l = self.model.n, self.model.m, self.model.l
        x, u, r = z0[:n], z0[n:n + m], z0[n + m:n + m + l]
        q = z0[n + m + l:] if self.robust else r
        xn, A, B = (np.array(a) for a in self.model.linearisation(x, u, r))
        M0, K = (np.array(a) for a in self._metric(x, q))
        M1, _ = (np.array(a) for a in self._metric(xn.ravel(), q))
        Phi = A + B @ K
        S = Phi.T @ M1 @ Phi
        try:
            Lc = np.linalg.cholesky(M0)
            Li = np.linalg.inv(Lc)
            _, V = np.linalg.eigh(Li @ S @ Li.T)
            return Li.T @ V[:, -1]
        except np.linalg.LinAlgError:
            return np.ones(n) / np.sqrt(max(np.trace(M0), 1e-12))

    def _vertex_starts(self, limit: int = 256) -> np.ndarray:
        """Starts at the vertices of the state and parameter boxes (inputs at their centre).

        Worst rates often sit at corners (found so by an independent review: a
        robust minimum at x and r both at vertices); at most ``limit`` of them.
        """
        n, m = self.model.n, self.model.m
        corner_dims = [j for j in range(self.box.shape[0]) if not n <= j < n + m]
        if 2 ** len(corner_dims) > limit:
            return np.zeros((0, self.box.shape[0]))
        grids = np.meshgrid(*[[0, 1]] * len(corner_dims), indexing="ij")
        bits = np.stack([g.ravel() for g in grids], axis=1)
        out = np.tile(self.box.mean(axis=1), (bits.shape[0], 1))
        for col, j in enumerate(corner_dims):
            out[:, j] = self.box[j, 0] + bits[:, col] * (self.box[j, 1] - self.box[j, 0])
        return out

    def _into_domain(self, z):
        """Move ``u`` (``x+`` is affine in it) so that a nearly feasible successor lies in ``X``."""
        n, m, l = self.model.n, self.model.m, self.model.l
        z = np.clip(z, self.box[:, 0], self.box[:, 1])
        x, u, r = z[:n], z[n:n + m], z[n + m:n + m + l]
        xn, _, B = (np.array(a) for a in self.model.linearisation(x, u, r))
        X = self.model.state_box
        span = X[:, 1] - X[:, 0]
        target = np.clip(xn.ravel(), X[:, 0] + 1e-12 * span, X[:, 1] - 1e-12 * span)
        du = np.linalg.lstsq(B, target - xn.ravel(), rcond=None)[0]
        z = z.copy()
        z[n:n + m] = np.clip(u + du, self.model.input_box[:, 0], self.model.input_box[:, 1])
        return z

    def search(self, starts: np.ndarray, problem: RateProblem | None = None,
               weights=None) -> FalsifierResult:
        """Run IPOPT from each start and keep the local minima inside the domain.

        Parameters
        ----------
        starts : ndarray, shape (k, d)
            Start points ``z``.
        problem : RateProblem, optional
            Used to re-evaluate the rates in floating point (built if None).
        weights : array_like, optional
            The network's weights (required when built with ``network``).

        Returns
        -------
        FalsifierResult
        """
        from .verify import rate_problem

        t0 = time.perf_counter()
        starts = np.vstack([np.atleast_2d(np.asarray(starts, float)), self._vertex_starts()])
        p = np.zeros(0)
        if self.network is not None:
            if weights is None:
                raise ValueError("this falsifier searches a network: give its weights")
            p = np.asarray(weights, dtype=float)
            self._metric = self.network.casadi_function(p)
        problem = problem or rate_problem(self.model, self._metric, self.robust,
                                          network=self.network, weights=weights)
        starts = np.clip(np.atleast_2d(np.asarray(starts, float)), self.box[:, 0], self.box[:, 1])
        found = []
        d = self.box.shape[0]
        lbx = np.concatenate([self.box[:, 0], -np.inf * np.ones(self.model.n)])
        ubx = np.concatenate([self.box[:, 1], np.inf * np.ones(self.model.n)])
        for z0 in starts:
            w0 = np.concatenate([z0, self._start_direction(z0)])
            sol = self.solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=self.lbg, ubg=self.ubg)
            found.append(self._into_domain(np.array(sol["x"]).ravel()[:d]))
        pts = np.array(found + list(starts))
        rates = centre_rates(problem, pts)
        ok = np.isfinite(rates)
        pts, rates = pts[ok], rates[ok]
        order = np.argsort(rates, kind="stable")
        pts, rates = pts[order], rates[order]
        worst = float(rates[0]) if rates.size else float("inf")
        return FalsifierResult(worst, _point_dict(problem, pts[0]) if rates.size else {}, pts,
                               rates, int(starts.shape[0]), time.perf_counter() - t0)


class FalsifierCounterexamples:
    """Counterexamples for training: the falsifier's local minima below the design rates.

    A callable for :func:`ccm_casadi.training.train`'s ``counterexamples``
    argument. After each round it searches the current pair's worst nominal
    and robust rates from seeded random starts and from the previous round's
    minima, and returns every local minimum whose rate is below ``β + margin``
    (nominal) or ``β_ℓ + margin`` (robust) as training points. The NLPs are
    built once, with the weights as a parameter.

    Parameters
    ----------
    model : Model
        The plant.
    network : MetricNetwork
        The architecture being trained.
    beta, beta_relaxed : float or None
        Design rates (``beta_relaxed=None``: no robust search).
    starts : int
        Random starts per domain and round.
    margin : float
        Points below the rate plus this margin are returned.
    seed : int
        Seed of the random starts.
    """

    def __init__(self, model: Model, network, beta: float, beta_relaxed: float | None,
                 starts: int = 24, margin: float = 0.01, seed: int = 0):
        self.model, self.network = model, network
        self.targets = {False: float(beta)}
        if beta_relaxed is not None:
            self.targets[True] = float(beta_relaxed)
        self.searchers = {robust: Falsifier(model, robust=robust, network=network)
                          for robust in self.targets}
        self.starts, self.margin = int(starts), float(margin)
        self.rng = np.random.default_rng(seed)
        self.previous = {robust: np.zeros((0, s.box.shape[0])) for robust, s in
                         self.searchers.items()}
        self.log = []

    def __call__(self, weights, round_index: int) -> np.ndarray:
        """Training points ``(x, u, r, r̂)`` where the pair falls below the design rates.

        Parameters
        ----------
        weights : ndarray
            The pair's current weights.
        round_index : int
            The training round just solved.

        Returns
        -------
        ndarray, shape (k, n + m + 2 l)
        """
        n, m, l = self.model.n, self.model.m, self.model.l
        rows = []
        entry = {"round": int(round_index)}
        for robust, searcher in self.searchers.items():
            box = searcher.box
            starts = np.vstack([self.rng.uniform(box[:, 0], box[:, 1],
                                                 (self.starts, box.shape[0])),
                                self.previous[robust]])
            found = searcher.search(starts, weights=weights)
            bad = found.rates < self.targets[robust] + self.margin
            pts = found.points[bad]
            _, first = np.unique(np.round(pts, 9), axis=0, return_index=True)
            pts = pts[np.sort(first)]          # distinct points, exact values, worst first
            self.previous[robust] = pts[:self.starts]
            entry["robust" if robust else "nominal"] = {"worst": found.worst_rate,
                                                        "below": int(pts.shape[0])}
            if pts.size:
                rows.append(pts if robust else np.hstack([pts, pts[:, n + m:n + m + l]]))
        self.log.append(entry)
        return np.vstack(rows) if rows else np.zeros((0, n + m + 2 * l))
