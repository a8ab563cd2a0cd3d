"""Offline learning of the metric and gain (the paper's Algorithm 1), with IPOPT.

Data
    A grid over ``u × x × r`` with the successor ``x+`` and the exact
    Jacobians ``A``, ``B`` at every point (:func:`grid_data`). A transition
    whose successor leaves the state box is outside the problem (the plant is
    operated inside its state constraints) and is dropped; the number dropped
    is reported.

Loss
    For every point the Siamese evaluation of one network at ``x`` and at
    ``x+`` gives ``Ω = (1−β) M(x) − Φᵀ M(x+) Φ`` with ``Φ = A + B K(x)``.
    The residual of a point is the hinge ``max(0, ε − λ_min(Ω))`` for
    ``n ≤ 2`` (``λ_min`` in closed form) and, for larger ``n``, the paper's
    hinges ``max(0, −|Ω_(1,j)|)`` on the leading principal minors of
    ``Ω − ε I``. The loss is half the sum of squared residuals: smooth
    (continuously differentiable), and zero exactly when every point satisfies
    ``Ω ⪰ ε I``.

Solver
    IPOPT minimises the loss over the flat weight vector. Its Hessian is the
    Gauss–Newton matrix ``Jᵀ J`` of the active residuals, handed to IPOPT as
    the Hessian of the Lagrangian; residuals and their Jacobians come from one
    CasADi per-point Function, compiled to C once and applied to all points
    with ``Function.map`` (the graph does not grow with the number of points).
    Plain IPOPT on this loss takes huge Gauss–Newton steps when few residuals
    are active and stalls (measured: 16 % of points satisfied after 300
    iterations); so IPOPT solves a sequence of proximal problems
    ``min ½‖r(θ)‖² + μ/2 ‖θ − θ_k‖²`` (a Levenberg–Marquardt outer loop: ``μ``
    shrinks after a step that lowers the loss and grows after one that does
    not). The NLP is built once per round and re-solved with ``(θ_k, μ)`` as
    parameters.

Refinement
    After each solve a check on random points that training never saw looks
    for violations; the worst are added to the training set and IPOPT starts
    again from the current weights (counterexample-guided refinement), until
    the check passes or the round budget ends.

Robustness (Proposition 1)
    Points can carry a metric parameter ``r̂`` different from the plant
    parameter ``r``; with the relaxed rate ``β_ℓ`` they enforce the
    cross-parameter condition.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Callable

import casadi as ca
import numpy as np

from .certificate import (
    box_grid,
    grid_product,
    in_state_box,
    linearise_batch,
    successor_inside,
)
from .model import Model
from .network import MetricNetwork

__all__ = ["TrainingSettings", "TrainingData", "points_data", "grid_data", "RoundLog",
           "TrainingResult", "train"]


@dataclass(frozen=True)
class TrainingSettings:
    """Settings of the training.

    Attributes
    ----------
    beta : float
        Designed contraction rate ``β``.
    beta_relaxed : float or None
        Robust rate ``β_ℓ`` enforced on cross-parameter points (``None``: not
        enforced).
    epsilon : float
        Margin ``ε`` of ``Ω ⪰ ε I``.
    beta_margin : float
        Training uses ``β + beta_margin`` (and ``β_ℓ + beta_margin``) so that the
        certificate at ``β`` has room between grid points.
    x_count, u_count, r_count : int
        Initial grid: points per state, input and parameter direction.
    robust_r_count : int
        Points per parameter direction of the ``(r̂, r)`` pairs of the robust
        condition (every ordered pair with ``r̂ ≠ r``).
    robust_x_count : int
        Points per state direction for the robust condition.
    robust_check_x_count : int or None
        Points per state direction of the lattice searched for robust
        counterexamples (``None``: ``2 robust_x_count − 1``).
    rounds : int
        Budget of refinement rounds (the first solve counts as one).
    max_iter : int
        Proximal (Levenberg–Marquardt) steps per round; each is one IPOPT solve.
    inner_iter : int
        IPOPT iterations per proximal step.
    damping : float
        Initial weight ``μ`` of the proximal term ``μ/2 ‖θ − θ_k‖²``.
    check_points : int
        Random points (and as many on the boxes' faces) checked after each
        round to find counterexamples, besides a lattice.
    add_per_round : int
        Largest number of counterexamples added per round.
    seed : int
        Seed of the weight initialisation and of the random check points.
    jit : bool
        Compile the per-point function to C (much faster; needs a C compiler).
    """

    beta: float
    beta_relaxed: float | None = None
    epsilon: float = 1e-3
    beta_margin: float = 0.005
    x_count: int = 7
    u_count: int = 3
    r_count: int = 3
    robust_r_count: int = 2
    robust_x_count: int = 5
    robust_check_x_count: int | None = None
    rounds: int = 8
    max_iter: int = 150
    inner_iter: int = 3
    damping: float = 1e-2
    check_points: int = 20_000
    add_per_round: int = 1500
    seed: int = 0
    jit: bool = True


@dataclass
class TrainingData:
    """Training points ``{r̂, r, x_k, x_{k+1}, A_k, B_k}`` of Algorithm 1.

    Attributes
    ----------
    x, x_next : ndarray, shape (N, n)
    A : ndarray, shape (N, n, n)
    B : ndarray, shape (N, n, m)
    r_metric : ndarray, shape (N, l)
        Parameter at which the network is evaluated (``r̂``).
    r_plant : ndarray, shape (N, l)
        Parameter of the plant that produced ``x+, A, B`` (``r``).
    u : ndarray, shape (N, m)
    beta : ndarray, shape (N,)
        Rate required at each point.
    """

    x: np.ndarray
    x_next: np.ndarray
    A: np.ndarray
    B: np.ndarray
    r_metric: np.ndarray
    r_plant: np.ndarray
    u: np.ndarray
    beta: np.ndarray

    def __len__(self):
        return self.x.shape[0]

    def packed(self) -> np.ndarray:
        """Columns ``[x; x+; vec A; vec B; r̂; β]`` (CasADi's column-major vec)."""
        N = len(self)
        return np.hstack([self.x, self.x_next, self.A.transpose(0, 2, 1).reshape(N, -1),
                          self.B.transpose(0, 2, 1).reshape(N, -1), self.r_metric,
                          self.beta[:, None]]).T

    def concat(self, other: "TrainingData") -> "TrainingData":
        """Both sets of points together.

        Parameters
        ----------
        other : TrainingData
            Points appended after these.

        Returns
        -------
        TrainingData
        """
        return TrainingData(*[np.concatenate([getattr(self, f), getattr(other, f)])
                              for f in ("x", "x_next", "A", "B", "r_metric", "r_plant", "u",
                                        "beta")])


def points_data(model: Model, X, U, R_plant, R_metric, beta) -> tuple:
    """Training points at given ``(x, u, r, r̂)``, transitions leaving the box dropped.

    Parameters
    ----------
    model : Model
        The plant.
    X, U, R_plant, R_metric : ndarray
        States, inputs, plant parameters and metric parameters, one row each.
    beta : float
        Rate required at these points.

    Returns
    -------
    data : TrainingData
    dropped : int
        Number of points whose successor leaves the state box.
    """
    xn, A, B = linearise_batch(model, X, U, R_plant)
    keep = in_state_box(model, xn)
    data = TrainingData(X[keep], xn[keep], A[keep], B[keep], R_metric[keep], R_plant[keep],
                        U[keep], np.full(int(keep.sum()), float(beta)))
    return data, int((~keep).sum())


def grid_data(model: Model, settings: TrainingSettings) -> tuple:
    """The initial grid of Algorithm 1 (nominal points, then robust pairs).

    Parameters
    ----------
    model : Model
        The plant.
    settings : TrainingSettings
        Grid sizes and rates.

    Returns
    -------
    data : TrainingData
    dropped : int
        Points dropped because their successor leaves the state box.
    """
    s = settings
    X, U, R = grid_product(box_grid(model.state_box, s.x_count),
                           box_grid(model.input_box, s.u_count),
                           box_grid(model.parameter_box, s.r_count))
    data, dropped = points_data(model, X, U, R, R, s.beta + s.beta_margin)
    if s.beta_relaxed is not None:
        Rg = box_grid(model.parameter_box, s.robust_r_count)
        pairs = [(a, b) for a in Rg for b in Rg if np.any(a != b)]
        Xg = box_grid(model.state_box, s.robust_x_count)
        Ug = box_grid(model.input_box, s.u_count)
        for r_hat, r in pairs:
            X, U = grid_product(Xg, Ug)
            N = X.shape[0]
            more, d = points_data(model, X, U, np.tile(r, (N, 1)), np.tile(r_hat, (N, 1)),
                                  s.beta_relaxed + s.beta_margin)
            data, dropped = data.concat(more), dropped + d
    return data, dropped


def _point_residual(net: MetricNetwork, model: Model, epsilon: float):
    """Per-point residuals and the transposed Jacobian, as CasADi SX."""
    n, m, l = model.n, model.m, model.l
    theta = ca.SX.sym("theta", net.n_weights)
    d = ca.SX.sym("d", 2 * n + n * n + n * m + l + 1)
    x, xn = d[0:n], d[n:2 * n]
    k = 2 * n
    A = ca.reshape(d[k:k + n * n], n, n)
    k += n * n
    B = ca.reshape(d[k:k + n * m], n, m)
    k += n * m
    r_hat, beta = d[k:k + l], d[k + l]
    M, K = net.symbolic(theta, x, r_hat)
    M_next, _ = net.symbolic(theta, xn, r_hat)
    Phi = A + ca.mtimes(B, K)
    Om = (1 - beta) * M - ca.mtimes([Phi.T, M_next, Phi])
    if n == 1:
        res = ca.fmax(0, epsilon - Om[0, 0])
    elif n == 2:
        a, b, c = Om[0, 0], Om[0, 1], Om[1, 1]
        lam_min = 0.5 * (a + c) - ca.sqrt(0.25 * (a - c) ** 2 + b ** 2 + 1e-12)
        res = ca.fmax(0, epsilon - lam_min)
    else:
        Oe = Om - epsilon * ca.SX.eye(n)
        res = ca.vertcat(*[ca.fmax(0, -ca.det(Oe[:j, :j])) for j in range(1, n + 1)])
    return theta, d, res


def _jit_options() -> dict:
    """Options compiling a CasADi Function to C in a temporary folder."""
    import tempfile
    return {"jit": True, "compiler": "shell", "jit_cleanup": True,
            "jit_options": {"flags": ["-O1"], "verbose": False,
                            "directory": tempfile.gettempdir() + "/"}}


class _LossOracle:
    """Residuals, loss, gradient and Gauss–Newton Hessian over all points."""

    def __init__(self, residual: ca.Function, jacobian: ca.Function, packed: np.ndarray):
        N = packed.shape[1]
        self.D = packed
        self.res_map = residual.map(N, "thread", 2)
        self.jac_map = jacobian.map(N, "thread", 2)
        self.n_res = residual.size1_out(0)
        self._key = None
        self.last_res = None
        self.f_evals = 0
        self.j_evals = 0

    def residuals(self, theta):
        self.f_evals += 1
        return np.array(self.res_map(theta, self.D)).ravel(order="F")

    def loss(self, theta):
        r = self.residuals(theta)
        return 0.5 * float(r @ r)

    def jac(self, theta):
        key = theta.tobytes()
        if key != self._key:
            self.j_evals += 1
            r, Jt = self.jac_map(theta, self.D)
            self._res = np.array(r).ravel(order="F")
            self._Jt = np.array(Jt)
            self._key = key
            self.last_res = self._res
        return self._res, self._Jt

    def all_satisfied(self, theta) -> bool:
        """Whether every residual is zero up to rounding (``≤ 1e-12``)."""
        return bool(np.max(self.residuals(theta), initial=0.0) <= 1e-12)

    def fraction_satisfied(self, res):
        return float(np.mean(np.all(res.reshape(-1, self.n_res) <= 1e-12, axis=1)))


class _OracleCallback(ca.Callback):
    """A CasADi Callback on the loss oracle with fixed input and output sparsities."""

    def __init__(self, name, oracle, P, sparsity_in, sparsity_out):
        ca.Callback.__init__(self)
        self.oracle, self.P = oracle, P
        self._in, self._out = sparsity_in, sparsity_out
        self.construct(name, {"enable_fd": False})

    def get_n_in(self):
        return len(self._in)

    def get_n_out(self):
        return len(self._out)

    def get_sparsity_in(self, i):
        return self._in[i]

    def get_sparsity_out(self, i):
        return self._out[i]


class _Loss(_OracleCallback):
    """``θ -> ½‖r(θ)‖²`` (the NLP's objective expression)."""

    def __init__(self, oracle, P):
        super().__init__("loss", oracle, P, [ca.Sparsity.dense(P, 1)], [ca.Sparsity.dense(1, 1)])

    def eval(self, arg):
        return [self.oracle.loss(np.array(arg[0]).ravel())]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._jac = _LossJacobian(self.oracle, self.P)
        x, out = ca.MX.sym("x", self.P), ca.MX.sym("f", 1)
        return ca.Function(name, [x, out], [self._jac(x)], inames, onames, opts)


class _LossJacobian(_OracleCallback):
    """Row gradient of the loss (CasADi asks for it when it builds the NLP)."""

    def __init__(self, oracle, P):
        super().__init__("loss_jacobian", oracle, P, [ca.Sparsity.dense(P, 1)],
                         [ca.Sparsity.dense(1, P)])

    def eval(self, arg):
        res, Jt = self.oracle.jac(np.array(arg[0]).ravel())
        return [ca.DM(Jt @ res).T]


class _Gradient(_OracleCallback):
    """``(θ, p) -> (f, ∇f)`` of the proximal loss, ``p = [θ_k; μ]``."""

    def __init__(self, oracle, P, monitor):
        self.monitor = monitor
        super().__init__("grad_f", oracle, P,
                         [ca.Sparsity.dense(P, 1), ca.Sparsity.dense(P + 1, 1)],
                         [ca.Sparsity.dense(1, 1), ca.Sparsity.dense(P, 1)])

    def eval(self, arg):
        theta = np.array(arg[0]).ravel()
        p = np.array(arg[1]).ravel()
        res, Jt = self.oracle.jac(theta)
        step = theta - p[:-1]
        loss = 0.5 * float(res @ res)
        self.monitor(loss, res)
        return [loss + 0.5 * p[-1] * float(step @ step), Jt @ res + p[-1] * step]


class _Hessian(_OracleCallback):
    """Gauss–Newton Hessian ``σ (J_aᵀ J_a + μ I)`` over the active residuals."""

    def __init__(self, oracle, P):
        super().__init__("hess_lag", oracle, P,
                         [ca.Sparsity.dense(P, 1), ca.Sparsity.dense(P + 1, 1),
                          ca.Sparsity.dense(1, 1), ca.Sparsity.dense(0, 1)],
                         [ca.Sparsity.upper(P)])

    def eval(self, arg):
        res, Jt = self.oracle.jac(np.array(arg[0]).ravel())
        mu = float(arg[1][-1])
        active = np.flatnonzero(res > 0)
        Ja = Jt[:, active]
        H = float(arg[2]) * (Ja @ Ja.T + mu * np.eye(self.P))
        return [ca.DM(ca.Sparsity.upper(self.P), _upper_nonzeros(H))]


def _upper_nonzeros(H):
    """Nonzeros of the upper triangle of ``H`` in CasADi's column-major order.

    Column ``j`` holds rows ``0..j``; NumPy's lower-triangle indices ``(i, j)``,
    row-major, visit exactly the transposed pattern in that order.
    """
    i, j = np.tril_indices(H.shape[0])
    return H[j, i]


@dataclass
class RoundLog:
    """What one training round did.

    Attributes
    ----------
    round : int
    points : int
        Training points in this round.
    iterations : int
        IPOPT iterations.
    seconds : float
        Wall time of the round (solve and check).
    loss : float
        Final loss.
    fraction_satisfied : float
        Fraction of training points with zero residual.
    status : str
        IPOPT's return status.
    check_points : int
        Random points checked after the solve.
    violations : int
        Checked points violating the condition.
    worst_check_rate : float
        Smallest margin ``rate − required`` found by the check.
    added : int
        Counterexamples added to the training set for the next round.
    """

    round: int
    points: int
    iterations: int
    seconds: float
    loss: float
    fraction_satisfied: float
    status: str
    check_points: int
    violations: int
    worst_check_rate: float
    added: int


@dataclass
class TrainingResult:
    """Trained weights and how they were obtained.

    Attributes
    ----------
    weights : ndarray
        Flat weight vector ``θ``.
    rounds : list of RoundLog
    seconds : float
        Total wall time.
    points : int
        Training points in the last round.
    dropped : int
        Initial grid points dropped because ``x+`` leaves the state box.
    converged : bool
        Whether the last check found no violation.
    settings : dict
    """

    weights: np.ndarray
    rounds: list
    seconds: float
    points: int
    dropped: int
    converged: bool
    settings: dict = field(default_factory=dict)

    @property
    def solver_status(self) -> str:
        """IPOPT status of the last round."""
        return self.rounds[-1].status if self.rounds else ""


def _check_points(model: Model, s: TrainingSettings, rng) -> list:
    """Points for the counterexample search, none of them on the held-out grid.

    Random points in the boxes, random points on their faces and corners (each
    coordinate snapped to a bound with probability 0.3: the hardest points of a
    plant often lie there), and a lattice with ``2 k − 1`` points per direction
    (the training nodes and the midpoints between them). For the robust
    condition, the same for ``(x, u)`` (snapping with probability 0.5) with every
    ordered pair of a ``(r̂, r)`` lattice of ``robust_r_count + 3`` points per
    direction, which includes the parameter box's corners.
    """
    def uniform(box, N, snap_probability=0.0):
        v = rng.uniform(box[:, 0], box[:, 1], (N, box.shape[0]))
        if snap_probability:
            snap = rng.random(v.shape) < snap_probability
            side = np.where(rng.random(v.shape) < 0.5, box[:, 0], box[:, 1])
            v = np.where(snap, side, v)
        return v

    N = s.check_points
    xb, ub, rb = model.state_box, model.input_box, model.parameter_box
    lattice = grid_product(box_grid(xb, 2 * s.x_count - 1), box_grid(ub, 2 * s.u_count - 1),
                       box_grid(rb, 2 * s.r_count - 1))
    X = np.vstack([uniform(xb, N), uniform(xb, N, 0.3), lattice[0]])
    U = np.vstack([uniform(ub, N), uniform(ub, N, 0.3), lattice[1]])
    R = np.vstack([uniform(rb, N), uniform(rb, N, 0.3), lattice[2]])
    parts = [(X, U, R, R, s.beta + s.beta_margin)]
    if s.beta_relaxed is not None:
        Rg = box_grid(rb, s.robust_r_count + 3)
        pairs = [(a, b) for a in Rg for b in Rg if np.any(a != b)]
        x_check = s.robust_check_x_count or 2 * s.robust_x_count - 1
        XU = grid_product(box_grid(xb, x_check), box_grid(ub, 2 * s.u_count - 1))
        Xr = np.vstack([uniform(xb, N), uniform(xb, N, 0.5)] + [XU[0]] * len(pairs))
        Ur = np.vstack([uniform(ub, N), uniform(ub, N, 0.5)] + [XU[1]] * len(pairs))
        Rp = np.vstack([uniform(rb, N), uniform(rb, N, 0.5)]
                       + [np.tile(b, (len(XU[0]), 1)) for _, b in pairs])
        Rm = np.vstack([uniform(rb, N), uniform(rb, N, 0.5)]
                       + [np.tile(a, (len(XU[0]), 1)) for a, _ in pairs])
        parts.append((Xr, Ur, Rp, Rm, s.beta_relaxed + s.beta_margin))
    return parts


def train(model: Model, network: MetricNetwork, settings: TrainingSettings,
          initial_weights=None, progress: Callable[[str], None] | None = None,
          checkpoint: Callable[[np.ndarray, list], None] | None = None) -> TrainingResult:
    """Learn ``(M, K)`` by IPOPT with counterexample-guided refinement.

    Parameters
    ----------
    model : Model
        The plant.
    network : MetricNetwork
        Architecture of the metric network.
    settings : TrainingSettings
        Rates, grid, budget and seed.
    initial_weights : array_like, optional
        Start from these weights (e.g. a checkpoint) instead of a seeded
        initialisation.
    progress : callable, optional
        Called with a line of text about every two seconds and after each
        round (iteration, loss, fraction of training points satisfied).
    checkpoint : callable, optional
        Called as ``checkpoint(weights, rounds)`` after every round.

    Returns
    -------
    TrainingResult
    """
    from .certificate import contraction_rates

    s = settings
    say = progress or (lambda line: None)
    t_start = time.perf_counter()
    rng = np.random.default_rng(s.seed)
    theta = (network.initial_weights(s.seed) if initial_weights is None
             else np.asarray(initial_weights, dtype=float).copy())
    data, dropped = grid_data(model, s)
    P = network.n_weights
    th_sym, d_sym, res = _point_residual(network, model, s.epsilon)
    opts = _jit_options() if s.jit else {}
    residual = ca.Function("residual", [th_sym, d_sym], [res], opts)
    jacobian = ca.Function("residual_jacobian", [th_sym, d_sym],
                           [res, ca.jacobian(res, th_sym).T], opts)
    rounds = []
    converged = False
    check_sets = _check_points(model, s, rng)
    for k in range(s.rounds):
        t_round = time.perf_counter()
        oracle = _LossOracle(residual, jacobian, data.packed())
        state = {"last": time.perf_counter(), "iter": 0}

        def monitor(f, r, state=state, oracle=oracle, k=k):
            state["iter"] += 1
            now = time.perf_counter()
            if now - state["last"] >= 2.0:
                state["last"] = now
                say(f"  round {k + 1} iter {state['iter']:4d}  loss {f:.3e}  "
                    f"satisfied {100 * oracle.fraction_satisfied(r):6.2f}%  "
                    f"({now - t_start:.0f} s)")

        cbs = (_Loss(oracle, P), _Gradient(oracle, P, monitor), _Hessian(oracle, P))
        x, p = ca.MX.sym("theta", P), ca.MX.sym("p", P + 1)
        prox = cbs[0](x) + 0.5 * p[P] * ca.sumsqr(x - p[:P])
        solver = ca.nlpsol("training", "ipopt", {"x": x, "p": p, "f": prox}, {
            "grad_f": cbs[1], "hess_lag": cbs[2], "print_time": False,
            "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.max_iter": s.inner_iter,
            "ipopt.tol": 1e-14, "ipopt.acceptable_iter": 0, "error_on_fail": False})
        loss = oracle.loss(theta)
        mu = s.damping
        iterations, status = 0, "Solve_Succeeded"
        for _ in range(s.max_iter):
            if oracle.all_satisfied(theta):
                break
            sol = solver(x0=theta, p=np.append(theta, mu))
            trial = np.array(sol["x"]).ravel()
            trial_loss = oracle.loss(trial)
            iterations += int(solver.stats()["iter_count"])
            status = str(solver.stats()["return_status"])
            if np.isfinite(trial_loss) and trial_loss < loss:
                theta, loss, mu = trial, trial_loss, max(mu / 3.0, 1e-9)
            else:
                mu *= 4.0
                if mu > 1e8:
                    break
        stats = {"iter_count": iterations, "return_status": status}
        res_final = oracle.residuals(theta)
        loss = 0.5 * float(res_final @ res_final)
        frac = oracle.fraction_satisfied(res_final)
        # counterexample search on random points training never saw
        batch = network.batch(theta)
        found = []
        n_checked = 0
        worst = np.inf
        for X, U, Rp, Rm, beta in check_sets:
            inside = successor_inside(model, X, U, Rp)
            Xi, Ui, Rpi, Rmi = X[inside], U[inside], Rp[inside], Rm[inside]
            n_checked += Xi.shape[0]
            margin = contraction_rates(batch, model, Xi, Ui, Rpi, Rmi) - beta
            worst = min(worst, float(margin.min()))
            bad = np.flatnonzero(margin <= 0)
            bad = bad[np.argsort(margin[bad])]
            found.append((Xi[bad], Ui[bad], Rpi[bad], Rmi[bad], beta))
        violations = sum(f[0].shape[0] for f in found)
        added = 0
        if violations:
            per = max(1, s.add_per_round // len(found))
            for X, U, Rp, Rm, beta in found:
                if X.shape[0]:
                    more, _ = points_data(model, X[:per], U[:per], Rp[:per], Rm[:per], beta)
                    data = data.concat(more)
                    added += len(more)
        log = RoundLog(round=k + 1, points=len(oracle.D.T), iterations=int(stats["iter_count"]),
                       seconds=time.perf_counter() - t_round, loss=loss,
                       fraction_satisfied=frac, status=str(stats["return_status"]),
                       check_points=n_checked, violations=violations,
                       worst_check_rate=worst, added=added)
        rounds.append(log)
        if checkpoint is not None:
            checkpoint(theta, rounds)
        say(f"round {k + 1}: {log.points} points, {log.iterations} iterations, loss {loss:.2e}, "
            f"{100 * frac:.2f}% satisfied, check {violations}/{n_checked} violations "
            f"(worst margin {worst:+.4f}), {log.seconds:.1f} s [{log.status}]")
        if violations == 0:
            converged = True
            break
    return TrainingResult(weights=theta, rounds=rounds, seconds=time.perf_counter() - t_start,
                          points=rounds[-1].points, dropped=dropped, converged=converged,
                          settings=asdict(s))
