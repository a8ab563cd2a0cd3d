"""The falsifier: a local search for the worst rate (an upper bound, and counterexamples).

The rate at ``z = (x, u, r[, r̂])`` is ``ρ(z) = 1 − max_v vᵀ S(z) v`` over
``vᵀ M(x, r̂) v = 1``, with ``S = Φᵀ M(x+, r̂) Φ``. So the worst rate is the
smooth problem

    min_{z, v}  1 − vᵀ S(z) v   s.t.  vᵀ M(z) v = 1,  z in its box,  x+(z) ∈ X,

built once on the composed CasADi graph (the plant's exact Jacobians and the
metric Function) and solved by IPOPT from several starts.

Worst rates often sit at corners and faces of the box, where an interior-point
method only comes near: IPOPT pushes every start inward (``bound_push``,
``bound_frac``) and stops at a point close to, but not on, the corner, or, from
a corner whose successor leaves ``X``, walks away to another minimum. So the
best few points found (local minima and starts moved into the domain) are
*polished*: the coordinates within ``snap`` (a fraction of the box's width) of
a bound are put exactly on it and the NLP is re-solved over the others with
those fixed (equal bounds: IPOPT makes them parameters); a fixed coordinate
whose bound multiplier pulls inward is then released and the NLP solved again,
and so on for a few rounds (an active-set refinement, deterministic). The
snapped points are tried as they are, too.

Every point the falsifier returns is clipped to the box, re-evaluated in
floating point (:func:`ccm_casadi.verify.centre_rates`, the package's rate
kernel) and kept only if its successor lies in ``X``: the result is a
*sampled* figure, an upper bound of the minimum, never a certificate.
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
        Every local minimum found inside the domain, worst first (each in the
        box, with its successor in ``X``).
    rates : ndarray, shape (k,)
        Their rates.
    starts : int
        Number of starts.
    seconds : float
        Wall time (the polish included).
    polished : int
        Points polished (snapped to their active bounds and re-solved).
    polish_seconds : float
        Wall time of the polish alone.
    """

    worst_rate: float
    worst_point: dict
    points: np.ndarray
    rates: np.ndarray
    starts: int
    seconds: float
    polished: int = 0
    polish_seconds: float = 0.0


class Falsifier:
    """Multi-start IPOPT search for the worst rate (built once, re-solved per start).

    After the starts, the best ``polish`` distinct local minima and the best
    ``polish`` distinct starts moved into the domain are polished (see the
    module docstring): near-active coordinates put exactly on their bounds and
    the NLP re-solved over the others, by a second IPOPT instance whose start
    is not pushed off the bounds (``bound_push = bound_frac = 1e-9``). Both
    instances keep ``bound_relax_factor = 0``, so IPOPT never steps outside
    the box; every point is still clipped to it and its successor moved into
    ``X`` before its rate is evaluated.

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
    polish : int
        How many of the best distinct points found are polished (0: none).
    snap : float
        A coordinate within ``snap`` times its box width of a bound counts as
        on it (snapped and fixed there while polishing).
    polish_rounds : int
        Fix / re-solve / release rounds per polished point.
    """

    def __init__(self, model: Model, metric: ca.Function | None = None, robust: bool = False,
                 max_iter: int = 150, network=None, polish: int = 8, snap: float = 1e-2,
                 polish_rounds: int = 4):
        self.model, self.robust = model, bool(robust)
        self.network, self.weights = network, None
        self.polish, self.snap = int(polish), float(snap)
        self.polish_rounds = int(polish_rounds)
        if self.polish < 0 or self.polish_rounds < 0 or not 0 <= self.snap < 0.5:
            raise ValueError(f"polish and polish_rounds must be ≥ 0 and 0 ≤ snap < 0.5, got "
                             f"{polish}, {polish_rounds}, {snap}")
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
        # bound_relax_factor 0: IPOPT never relaxes the box, so its iterates stay inside it
        opts = ipopt_options(tol=1e-9, max_iter=int(max_iter),
                             extra={"bound_relax_factor": 0.0})
        self.solver = ca.nlpsol("falsifier", "ipopt", nlp, opts)
        # the polish starts on (or next to) the active bounds: pushing its start inward by
        # IPOPT's default 1 % of the width would undo the snap of the free coordinates
        polish_opts = ipopt_options(tol=1e-10, max_iter=int(max_iter), extra={
            "bound_relax_factor": 0.0, "bound_push": 1e-9, "bound_frac": 1e-9})
        self.polisher = ca.nlpsol("falsifier_polish", "ipopt", nlp, polish_opts)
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
        if not (np.all(np.isfinite(xn)) and np.all(np.isfinite(B))):
            return z
        X = self.model.state_box
        span = X[:, 1] - X[:, 0]
        target = np.clip(xn.ravel(), X[:, 0] + 1e-12 * span, X[:, 1] - 1e-12 * span)
        du = np.linalg.lstsq(B, target - xn.ravel(), rcond=None)[0]
        z = z.copy()
        z[n:n + m] = np.clip(u + du, self.model.input_box[:, 0], self.model.input_box[:, 1])
        return z

    def _solve(self, solver, z0, p, fixed=None):
        """One IPOPT solve from ``z0`` (``fixed`` coordinates held at their values in ``z0``).

        Returns the minimiser moved into the domain and its bound multipliers
        (CasADi's sign: negative pulls below a lower bound, positive above an
        upper one), or None when IPOPT returned something not finite.
        """
        d, n = self.box.shape[0], self.model.n
        lbx = np.concatenate([self.box[:, 0], np.full(n, -np.inf)])
        ubx = np.concatenate([self.box[:, 1], np.full(n, np.inf)])
        if fixed is not None:    # equal bounds: IPOPT treats these as parameters
            lbx[:d][fixed] = ubx[:d][fixed] = z0[fixed]
        w0 = np.concatenate([z0, self._start_direction(z0)])
        sol = solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=self.lbg, ubg=self.ubg)
        w, lam = np.array(sol["x"]).ravel()[:d], np.array(sol["lam_x"]).ravel()[:d]
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(lam))):
            return None
        return self._into_domain(w), lam

    def _polish_point(self, z, p) -> list:
        """Snap one point's near-active coordinates to their bounds and re-solve, a few rounds.

        Each round fixes the coordinates within ``snap`` of a bound (exactly on
        it), tries that snapped point, re-solves the NLP over the other
        coordinates, and releases the fixed coordinates whose multiplier pulls
        into the box (they are never fixed again). It stops when a round fixes
        and releases nothing new (at once when nothing is near a bound).

        Parameters
        ----------
        z : ndarray, shape (d,)
            The point, in the box.
        p : ndarray
            The NLP's parameter (the network's weights).

        Returns
        -------
        list of ndarray
            Every point tried, in order (snapped points and re-solved minima).
        """
        lo, hi = self.box[:, 0], self.box[:, 1]
        near = self.snap * (hi - lo)
        fixed, released = np.zeros(z.size, bool), np.zeros(z.size, bool)
        target = z.copy()
        tried, changed = [], False
        for _ in range(self.polish_rounds):
            at_lo = ~fixed & ~released & (z - lo <= near)
            at_hi = ~fixed & ~released & ~at_lo & (hi - z <= near)
            target = np.where(at_lo, lo, np.where(at_hi, hi, target))
            fixed |= at_lo | at_hi
            if not (changed or at_lo.any() or at_hi.any()):
                break
            z = np.where(fixed, target, z)
            if at_lo.any() or at_hi.any():
                tried.append(z)
            out = self._solve(self.polisher, z, p, fixed)
            if out is None:
                break
            z, lam = out
            tried.append(z)
            pull = fixed & np.where(target == lo, lam > 1e-8, lam < -1e-8)
            fixed &= ~pull
            released |= pull
            changed = bool(pull.any())
        return tried

    def _polish(self, groups, p):
        """Polish the best ``polish`` distinct points of each group (finite rates, worst first).

        Parameters
        ----------
        groups : list of (ndarray, ndarray)
            ``(points, rates)``: the local minima, and the starts moved into the
            domain (a start at a corner is often worse than the local minima
            but next to the worst one, which IPOPT started there does not reach).
        p : ndarray
            The NLP's parameter (the network's weights).

        Returns
        -------
        ndarray, shape (k, d)
            Every point tried.
        int
            Points polished.
        """
        lo, span = self.box[:, 0], self.box[:, 1] - self.box[:, 0]
        span = np.where(span > 0, span, 1.0)
        chosen, keys = [], set()
        for pts, rates in groups:
            count = 0
            for i in np.argsort(np.where(np.isfinite(rates), rates, np.inf), kind="stable"):
                if count >= self.polish or not np.isfinite(rates[i]):
                    break
                key = tuple(np.round((pts[i] - lo) / span, 6))
                if key not in keys:
                    keys.add(key)
                    chosen.append(pts[i])
                    count += 1
        tried = [q for z in chosen for q in self._polish_point(z, p)]
        return np.array(tried).reshape(-1, self.box.shape[0]), len(chosen)

    def search(self, starts: np.ndarray, problem: RateProblem | None = None,
               weights=None) -> FalsifierResult:
        """Run IPOPT from each start, polish the best points and keep those inside the domain.

        Parameters
        ----------
        starts : ndarray, shape (k, d)
            Start points ``z`` (the box vertices are added).
        problem : RateProblem, optional
            Used to re-evaluate the rates in floating point (built if None).
        weights : array_like, optional
            The network's weights (required when built with ``network``).

        Returns
        -------
        FalsifierResult
            Every point returned lies in the box and has its successor in
            ``X``; its rate is the floating-point one of
            :func:`ccm_casadi.verify.centre_rates`.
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
        starts = np.clip(starts, self.box[:, 0], self.box[:, 1])
        found = [out[0] for out in (self._solve(self.solver, z0, p) for z0 in starts)
                 if out is not None]
        # the starts too, moved into the domain (a corner whose successor leaves X is often
        # next to the minimum, which IPOPT started there does not reach)
        pts = np.array(found + [self._into_domain(z0) for z0 in starts])
        rates = centre_rates(problem, pts)
        t1 = time.perf_counter()
        k = len(found)
        more, polished = (self._polish([(pts[:k], rates[:k]), (pts[k:], rates[k:])], p)
                          if self.polish > 0 else (pts[:0], 0))
        if more.size:
            rates = np.concatenate([rates, centre_rates(problem, more)])
            pts = np.vstack([pts, more])
        polish_seconds = time.perf_counter() - t1
        inside = np.all((pts >= self.box[:, 0]) & (pts <= self.box[:, 1]), axis=1)
        ok = np.isfinite(rates) & inside
        pts, rates = pts[ok], rates[ok]
        order = np.argsort(rates, kind="stable")
        pts, rates = pts[order], rates[order]
        worst = float(rates[0]) if rates.size else float("inf")
        return FalsifierResult(worst, _point_dict(problem, pts[0]) if rates.size else {}, pts,
                               rates, int(starts.shape[0]), time.perf_counter() - t0,
                               polished, polish_seconds)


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

    @classmethod
    def for_training(cls, model: Model, network, settings, seed: int) -> "FalsifierCounterexamples":
        """The counterexamples a training with ``settings`` uses.

        Points below the training's target ``β + beta_margin`` (and
        ``β_ℓ + beta_margin``), so that training converges once there are none.

        Parameters
        ----------
        model : Model
            The plant.
        network : MetricNetwork
            The architecture being trained.
        settings : TrainingSettings
            Gives ``beta``, ``beta_relaxed`` and ``beta_margin``.
        seed : int
            Seed of the random starts.

        Returns
        -------
        FalsifierCounterexamples
        """
        return cls(model, network, settings.beta, settings.beta_relaxed,
                   margin=settings.beta_margin, seed=seed)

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
