"""Offline learning of the metric and gain (the paper's Algorithm 1), with IPOPT.

Data
    A grid over ``u × x × r`` with the successor ``x+`` and the exact
    Jacobians ``A``, ``B`` at every point (:func:`grid_data`). A transition
    whose successor leaves the state box is outside the problem (the plant is
    operated inside its state constraints) and is dropped; the number dropped
    is reported. *Face points* (:func:`face_data`) are added: for every
    ``(x, r)`` of the grid and every face ``x+_i = bound`` of the state box, the
    least-norm input that puts the successor exactly on that face (kept when the
    input is in its box and the other successor components in theirs). The
    worst rate of a pair usually sits next to ``x+ ∈ ∂X``, a band the grid of
    inputs never samples.

Loss
    For every point the Siamese evaluation of one network at ``x`` and at
    ``x+`` gives ``Ω = (1−β) M(x) − Φᵀ M(x+) Φ`` with ``Φ = A + B K(x)``.
    The residual of a point is the hinge ``max(0, 2ε − λ_min(Ω))``
    (``λ_min`` in closed form for ``n ≤ 2``, by LAPACK's symmetric eigensolver
    with the derivative ``∂λ_min/∂Ω = v vᵀ`` of its unit eigenvector ``v``
    above). The paper writes hinges on the leading principal minors instead,
    and so did the package for ``n > 2`` (on ``Ω − 2ε I``) until the design key
    of such a plant carried ``"hinge": "lambda_min"`` (``run.design_key``).
    They are badly scaled: a minor of order ``j`` is a product of ``j``
    eigenvalues, so on the fermenter (``n = 3``, eigenvalues of ``Ω`` between
    0.003 and 0.08) the loss fell to 1e-13 while 4–23 % of the training points
    (by round) still had ``λ_min(Ω) < ε``; with ``λ_min`` every round's solve
    satisfies all of them. Beside them, the hinges ``w·max(0, c − L_kk)`` on the
    diagonal of ``L`` at every state and successor (``diagonal_floor`` c,
    ``diagonal_weight`` w) keep ``L Lᵀ`` away from 0: the gradient of
    ``L ↦ L Lᵀ`` vanishes there, so a metric that has collapsed onto its floor
    ``m I`` in some region stays there (on the paper example this took the
    falsified worst rates of seeds 0/1/2 from 0.20/0.27/0.18 to
    0.27/0.27/0.27). The loss is half the sum of squared residuals, plus an
    optional ridge term ``½ λ ‖θ‖²`` on the flat weights (``weight_decay`` λ;
    its part of the Gauss–Newton Hessian is ``λ I``). The ridge keeps the
    weights, and with them the network's curvature, small, which is what the
    verifier's bound per box loses most on: a box's affine bound is exact to
    first order, and on the paper example a constant metric's median bound gap
    on boxes an eighth of the domain wide is 0.03 against 0.21–0.27 for
    pairs trained without the ridge term and 0.11–0.15 with ``λ = 3e-5``. A
    point counts
    as *satisfied* when ``λ_min(Ω) ≥ ε``: the hinge aims at twice the margin
    that is checked, so a solve ends with every point a margin ``ε`` inside
    (not on the rounding-level edge of the hinge).

Evaluation
    Residuals, the Jacobian of the active residuals and the gradient come from
    one vectorised NumPy forward and backward pass of the ``tanh`` MLP over
    all points at once (both Siamese evaluations stacked, each distinct
    ``(x, r̂)`` once: the paper's 5 751 points need 3 951 of the 11 502
    evaluations, since grid points that differ only in ``u`` or in the plant's
    ``r`` share their state's), written straight
    into preallocated arrays (no CasADi-to-NumPy copies); the last two weight
    vectors evaluated are cached, so IPOPT's repeated requests at the same
    ``θ`` cost nothing. Measured on the paper example (2 shared cores): a
    forward pass over 5 751 points ≈ 7–9 ms and the Jacobian of the active
    residuals ≈ 38 ms, against 76 ms per residual call and 64 ms per Jacobian
    call (plus 9 s of matrix copies per round) for the per-point CasADi
    ``Function.map`` this replaces; round 1 went from 62–65 s (2 592 points,
    71 IPOPT iterations) to 8.5 s of solve (5 751 points with the face points,
    34 iterations), at a load average of about 6 on the 2 cores. Measured
    again on an idle machine before ``run.TRAINING_FORMAT`` 4 (seed 0, the
    same 105 + 155 + 23 iterations): the distinct evaluations (forward
    17 → 6 ms), the Jacobian's blocks as one small product per row instead of
    two broadcasts (51 → 15 ms at 5 751 active rows), the check's network
    evaluated once per distinct ``(x, r̂)`` (26 580 of its 620 307 robust
    lattice points) and the MUMPS options took the training from 34–38 s to
    20 s. The check then rates its points with the network in float32 and the
    entry-by-entry kernel :func:`_screen_rates` first, and only those near a
    decision again in float64 (:func:`_margins`; NumPy's float64 ``tanh``
    costs 26 ns an element on an AVX2 host, float32's 4 ns, and its stacked
    ``matmul`` of 2×2 and 3×3 matrices far more than their arithmetic). Seeds
    0–2 of the paper example, the chemostat, the fermenter and the defaults
    scenario trained to the same weights, bit for bit. Against the check
    before the screen, seed 0's checks took 1.7 s instead of 3.6 s and the
    fermenter's 2.7 s instead of 10.4 s (its training 5.4 s instead of 13 s);
    the entry-by-entry kernel alone took them from 2.2 s and 9.6 s.

Solver
    One IPOPT solve per round (``hessian="gauss-newton"``, the default)
    minimises the loss over the flat weight vector. Its Hessian is the
    Gauss–Newton matrix ``σ (J_aᵀ J_a + (μ + λ) I)`` of the active residuals (upper
    triangle by BLAS ``dsyrk``, handed over as the nonzeros of CasADi's
    upper-triangular sparsity with one copy). ``μ`` is a Levenberg–Marquardt
    damping updated inside the Hessian callback from the ratio of actual to
    predicted decrease of the last step, so that IPOPT's steps stay short while
    few residuals are active. (Nielsen's smooth update, ``μ ← μ max(1/3,
    1 − (2ρ − 1)³)``, was measured and not adopted: on the paper example's
    seeds 0–2 it took 65 / 111 / 59 IPOPT iterations instead of 172 / 93 /
    261, but the run's kept pair then proved β = 0.26 in 474 k boxes instead
    of 147 k and its robust bound was 0.0866 after 3.8 M of the 4 M boxes,
    where the pair then committed reached 0.1975. Adding the inactive hinges
    within ``ε`` of becoming active to ``J_a`` with residual 0 did the same:
    69 / 76 / 147 iterations, β = 0.26 proved in 468 k and 659 k boxes instead
    of 146 k and 140 k on seeds 0 and 1, robust bounds below 0 after 1 M.)
    IPOPT factorises that positive definite matrix with MUMPS without
    pivoting, scaling or reordering (``_DEFINITE_MUMPS``), on the OpenBLAS
    that CasADi bundles: a generic CORE2 build, whose ``dgemm`` ran at 16
    GFLOPS where NumPy's ran at 41 (measured on the 2-core AVX2 host).
    IPOPT's SPRAL, also linked into CasADi's IPOPT, gave the same weights to
    1e-10 but took 5.7× MUMPS's time in IPOPT's own work (paper example,
    seed 0, idle host: 6.4 s against 1.1 s in round 1, 11 s against 1.4 s in
    round 2).
    An iteration callback stops the solve as soon as
    every training point is satisfied (``λ_min(Ω) ≥ ε``), or when the hinges'
    part of the loss (without the ridge term, which does not fall to 0) fell by
    less than 10 % over the last 25 iterations (a few points the network cannot
    satisfy yet: the refinement goes on instead of spending the budget on
    them), and keeps the best iterate. (Until ``run.TRAINING_FORMAT`` 4 the
    test was ``λ_min(Ω) ≥ 1.9 ε``; the last points then crept from ``ε`` to
    ``1.9 ε`` for a long tail of short steps: on the paper example's seed 0,
    round 2 took 66 iterations to satisfy every point and 155 to reach 1.9 ε.
    With ``ε`` the training took 15 s instead of 20 s, in 4 rounds instead
    of 3, and its pair was as good: held-out worst 0.2709 against 0.2703,
    falsified worst rates 0.2674 / 0.2193 against 0.2665 / 0.2148, β = 0.26
    proved in 146 k boxes against 143 k.)
    ``hessian="limited-memory"`` uses IPOPT's L-BFGS instead and
    ``hessian="proximal"`` the older outer loop of short proximal IPOPT solves;
    both were measured slower on the paper example.

Refinement
    After each solve a check on points that training never saw (random points,
    points on the boxes' faces, a lattice between the training nodes and
    face points of that lattice, all linearised once) looks for violations;
    the worst are added to the training set and IPOPT starts again from the
    current weights (counterexample-guided refinement). An optional
    ``counterexamples`` callable (e.g. the falsifier) adds its own points. The
    training has converged when no check point and no training point has a
    rate below ``β + beta_margin/2`` and the callable has nothing to add.
    Then an optional ``verifier`` callable (the branch and bound of
    :mod:`ccm_casadi.verify`, see
    :class:`ccm_casadi.continuous_certificate.VerifierCounterexamples`) is
    asked whether the design rate is proved over the continuous domain; where
    it is not, its points join the training set and the rounds go on. Training
    stops when nothing is left to add, or when the round budget ends (a
    warning then goes to ``progress``).

Insensitivity to rounding
    A result must not depend on the last bits of a floating-point sum (the same
    seed elsewhere once differed by 1e-28 in the loss after round 1 and gave a
    much worse pair after round 2). So every decision is taken against a
    tolerance far above rounding: a solve stops at ``λ_min(Ω) ≥ ε`` on
    every point (hinge target ``2ε``), never at a loss of 1e-28; the check passes
    when every check point has a rate above ``β + beta_margin/2`` while the
    points added are those below ``β + beta_margin`` (hysteresis); the
    counterexamples are ranked by their margin rounded to 1e-9 with ties broken
    by index (a stable, fixed order); the check points are drawn once from the
    seed; reductions are plain NumPy sums in a fixed order. A test perturbs the
    initial weights by one part in 1e15 and asserts the same rounds and
    points and weights equal to 1e-6. The same command gives bit-identical
    numbers on one machine.

Robustness (Proposition 1)
    Points can carry a metric parameter ``r̂`` different from the plant
    parameter ``r``; with the relaxed rate ``β_ℓ`` they enforce the
    cross-parameter condition.

Interruption and resumption
    IPOPT's Python callbacks would swallow a ``KeyboardInterrupt`` (CasADi
    turns it into an evaluation failure). So while ``train`` runs in the main
    thread the first Ctrl-C only sets a flag (a ``KeyboardInterrupt`` caught in
    a callback does the same elsewhere); IPOPT's iteration callback then
    returns "stop" at the end of the current iteration (``User_Requested_Stop``,
    nothing printed), ``train`` writes a checkpoint and raises
    ``KeyboardInterrupt``. A second Ctrl-C raises at once. After every round the
    checkpoint receives the whole state (:func:`train`, ``checkpoint``) and
    ``train(..., initial_state=state)`` continues from it with the same weights,
    bit for bit, as an uninterrupted run.
"""

from __future__ import annotations

import contextlib
import inspect
import signal
import threading
import time
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Callable

import casadi as ca
import numpy as np
from scipy.linalg import blas

from .certificate import (
    box_grid,
    grid_product,
    in_state_box,
    linearise_batch,
)
from .errors import ConfigError
from .model import Model
from .network import MetricNetwork
from .rates import point_rates
from .solvers import SolverStats, ipopt_options, one_blas_thread
from .values import is_integer, is_real

__all__ = ["TrainingSettings", "TrainingData", "points_data", "grid_data", "face_data",
           "RoundLog", "TrainingResult", "train"]

#: Version of the checkpoint dictionary written by :func:`train`.
STATE_FORMAT = 1
#: A solve stops when its loss fell by less than 10 % over this many IPOPT iterations.
_STALL_WINDOW = 25
#: MUMPS options for a positive definite KKT matrix (``σ (JᵀJ + μ I)``, ``μ > 0``): no
#: pivoting, scaling or reordering is needed, and without them each factorisation of the
#: paper's dense 635 × 635 system took 25 % less time (measured: 2.0 s → 1.5 s in a
#: round of 105 iterations). IPOPT still reads the inertia from the factorisation.
_DEFINITE_MUMPS = {"mumps_pivtol": 0.0, "mumps_permuting_scaling": 0, "mumps_scaling": 0,
                   "mumps_pivot_order": 0}


_HESSIANS = ("gauss-newton", "limited-memory", "proximal")
#: The verifier's box budget when ``verifier_boxes`` is None: the committed pairs of the
#: paper example, the chemostat and the defaults scenario prove their design rate in
#: 30 000, 232 000 and 710 000 boxes (their reports' training verifier, target β).
VERIFIER_BOXES = 1_000_000


def _check_rate(name: str, value) -> None:
    if not (is_real(value) and 0 < value < 1):
        raise ConfigError(f"{name} must be a number in (0, 1), got {value!r}")


@dataclass(frozen=True)
class TrainingSettings:
    """Settings of the training.

    Every size and budget left at ``None`` is derived from the model's
    dimensions by :meth:`resolved` (which :func:`train` calls), so a plant
    trains without a ``[training]`` table. The values are checked when the
    settings are made: a bad one raises :class:`ccm_casadi.errors.ConfigError`
    naming the field.

    Attributes
    ----------
    beta : float
        Designed contraction rate ``β``.
    beta_relaxed : float or None
        Robust rate ``β_ℓ`` enforced on cross-parameter points (``None``: not
        enforced).
    epsilon : float
        Margin ``ε``: a point is satisfied when ``Ω ⪰ ε I``; the hinge aims at
        ``2ε``.
    beta_margin : float
        Training uses ``β + beta_margin`` (and ``β_ℓ + beta_margin``) so that the
        certificate at ``β`` has room between grid points.
    x_count, u_count, r_count : int or None
        Initial grid: points per state, input and parameter direction.
    robust_r_count : int or None
        Points per parameter direction of the ``(r̂, r)`` pairs of the robust
        condition (every ordered pair with ``r̂ ≠ r``).
    robust_x_count : int or None
        Points per state direction for the robust condition.
    robust_check_x_count : int or None
        Points per state direction of the lattice searched for robust
        counterexamples (``None``: ``2 robust_x_count − 1``).
    rounds : int or None
        Budget of refinement rounds (the first solve counts as one).
    max_iter : int or None
        IPOPT iterations per round (in all).
    inner_iter : int
        IPOPT iterations per proximal step (``hessian="proximal"`` only).
    damping : float
        Initial Levenberg–Marquardt damping ``μ`` of the Gauss–Newton Hessian.
    check_points : int or None
        Random points (and as many on the boxes' faces) checked after each
        round to find counterexamples, besides a lattice.
    add_per_round : int or None
        Largest number of counterexamples added per round.
    face_points : bool
        Add the face points of :func:`face_data` to the training and check sets.
    hessian : str
        ``"gauss-newton"`` (one IPOPT solve per round with the damped
        Gauss–Newton matrix), ``"limited-memory"`` (IPOPT's L-BFGS) or
        ``"proximal"`` (an outer Levenberg–Marquardt loop of ``inner_iter``-
        iteration IPOPT solves).
    diagonal_floor : float
        ``c``: the hinge ``w·max(0, c − L_kk)`` on the diagonal of ``L`` at every
        training state and successor joins the loss (0: none). Where ``L → 0``
        the metric sits on its floor ``m I`` and the gradient of ``L ↦ L Lᵀ``
        vanishes, so a pair that collapses there cannot recover (measured on
        the paper example: the seeds that failed had ``M ≈ m I`` at their worst
        point).
    diagonal_weight : float
        ``w > 0`` of that hinge.
    weight_decay : float or None
        ``λ ≥ 0`` of a ridge term ``½ λ ‖θ‖²`` on the flat weights ``θ``, added
        to the loss (its Gauss–Newton Hessian gains ``λ I``). ``None`` or 0:
        none. It keeps the network's weights, and with them its curvature, small,
        and the verifier's bound on a box is then tighter: on the paper example
        (training alone, seeds 0–2), ``λ = 3e-5`` took the median robust bound
        gap from 0.25–0.28 to 0.13–0.15 (``benchmarks/bench_training.py``,
        ``bound_gaps``) and every seed's pair was proved at ``β`` and ``β_ℓ``,
        where without it two of the three missed ``β_ℓ``. Its scale belongs to
        the plant (a larger ``λ`` costs rate margin: with 1e-4, seed 0 missed
        ``β``), so it is off by default; the README gives the measurements.
    verifier_boxes : int or None
        Box budget of the branch and bound asked, each time training has
        converged on its points, whether the design rate ``β`` is proved over
        the continuous nominal domain (the run's ``verifier`` callable; see
        :func:`train`). 0: training does not ask the verifier. ``None``:
        1 000 000.
    screen_check : bool or None
        Rate the check points with the network in float32 first and only those
        near a decision again in float64 (``None``, the default, or true); false
        rates every check point in float64. The decisions are the same either
        way up to rounding (see :func:`_margins`); false is there to confirm
        that on a plant of one's own, or for a network whose float32 evaluation
        overflows (the screen then falls back to float64 by itself, and
        :class:`RoundLog` counts it).
    seed : int
        Seed of the weight initialisation and of the random check points.
    jit : bool
        Unused (the NumPy batch pass needs no compiler; kept for old settings).
    """

    beta: float
    beta_relaxed: float | None = None
    epsilon: float = 1e-3
    beta_margin: float = 0.005
    x_count: int | None = None
    u_count: int | None = None
    r_count: int | None = None
    robust_r_count: int | None = None
    robust_x_count: int | None = None
    robust_check_x_count: int | None = None
    rounds: int | None = None
    max_iter: int | None = None
    inner_iter: int = 3
    damping: float = 1e-2
    check_points: int | None = None
    add_per_round: int | None = None
    face_points: bool = True
    hessian: str = "gauss-newton"
    diagonal_floor: float = 0.1
    diagonal_weight: float = 1.0
    weight_decay: float | None = None
    verifier_boxes: int | None = None
    screen_check: bool | None = None
    seed: int = 0
    jit: bool = True

    def __post_init__(self):
        _check_rate("beta", self.beta)
        if self.beta_relaxed is not None:
            _check_rate("beta_relaxed", self.beta_relaxed)
        if not (is_real(self.epsilon) and self.epsilon > 0):
            raise ConfigError(f"epsilon must be a positive number, got {self.epsilon!r}")
        if not (is_real(self.beta_margin) and self.beta_margin >= 0):
            raise ConfigError(f"beta_margin must be a number ≥ 0, got {self.beta_margin!r}")
        if self.beta + self.beta_margin >= 1:
            raise ConfigError(f"beta + beta_margin must be below 1, got "
                              f"{self.beta} + {self.beta_margin}")
        for name, least in (("x_count", 1), ("u_count", 1), ("r_count", 1),
                            ("robust_r_count", 2), ("robust_x_count", 1),
                            ("robust_check_x_count", 1), ("rounds", 1), ("max_iter", 1),
                            ("check_points", 1), ("add_per_round", 1)):
            value = getattr(self, name)
            if value is not None and not (is_integer(value) and value >= least):
                raise ConfigError(f"{name} must be an integer ≥ {least} or None, got {value!r}")
        if self.verifier_boxes is not None and not (
                is_integer(self.verifier_boxes) and self.verifier_boxes >= 0):
            raise ConfigError("verifier_boxes must be an integer ≥ 0 or None, got "
                              f"{self.verifier_boxes!r}")
        if not (is_integer(self.inner_iter) and self.inner_iter >= 1):
            raise ConfigError(f"inner_iter must be an integer ≥ 1, got {self.inner_iter!r}")
        if not (is_real(self.diagonal_floor) and self.diagonal_floor >= 0):
            raise ConfigError(f"diagonal_floor must be a number ≥ 0, got {self.diagonal_floor!r}")
        if not (is_real(self.diagonal_weight) and self.diagonal_weight > 0):
            raise ConfigError("diagonal_weight must be a positive number, got "
                              f"{self.diagonal_weight!r}")
        if self.weight_decay is not None and not (
                is_real(self.weight_decay) and self.weight_decay >= 0):
            raise ConfigError("weight_decay must be a number ≥ 0 or None, got "
                              f"{self.weight_decay!r}")
        if not (is_real(self.damping) and self.damping > 0):
            raise ConfigError(f"damping must be a positive number, got {self.damping!r}")
        if self.hessian not in _HESSIANS:
            raise ConfigError(f"hessian must be one of {', '.join(map(repr, _HESSIANS))}, "
                              f"got {self.hessian!r}")
        if not (is_integer(self.seed) and self.seed >= 0):
            raise ConfigError(f"seed must be an integer ≥ 0, got {self.seed!r}")
        for name in ("face_points", "jit"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ConfigError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if self.screen_check is not None and not isinstance(self.screen_check, (bool, np.bool_)):
            raise ConfigError(f"screen_check must be true, false or None, got "
                              f"{self.screen_check!r}")

    def resolved(self, model: Model) -> "TrainingSettings":
        """These settings with every ``None`` size and budget derived from the plant.

        The nominal grid aims at about 1 500 points: 3 values per input and
        parameter direction (2 when there are more than two such directions)
        and as many per state direction as that leaves (3 to 9). The robust
        pairs use the parameter box's corners and up to 5 values per state
        direction (3 for more than three states). The budgets grow with the number of points.

        Parameters
        ----------
        model : Model
            The plant; gives the dimensions ``n``, ``m`` and ``l``.

        Returns
        -------
        TrainingSettings
            A copy with no ``None`` among the sizes and budgets
            (``robust_check_x_count`` may stay ``None``).
        """
        n, m, l = model.n, model.m, model.l
        u = self.u_count or (3 if m <= 2 else 2)
        r = self.r_count or (3 if l <= 2 else 2)
        x = self.x_count or int(np.clip(round((1500 / (u ** m * r ** l)) ** (1 / n)), 3, 9))
        rr = self.robust_r_count or 2
        pairs = rr ** l * (rr ** l - 1)
        rx = self.robust_x_count or (min(x, 5) if n <= 3 else 3)
        grid = x ** n * u ** m * r ** l + (pairs * rx ** n * u ** m
                                           if self.beta_relaxed is not None else 0)
        return replace(
            self, x_count=x, u_count=u, r_count=r, robust_r_count=rr, robust_x_count=rx,
            rounds=self.rounds or 12, max_iter=self.max_iter or 400,
            check_points=self.check_points or 20_000,
            verifier_boxes=(VERIFIER_BOXES if self.verifier_boxes is None
                            else self.verifier_boxes),
            add_per_round=self.add_per_round or int(np.clip(grid // 4, 300, 1500)))


@dataclass
class TrainingData:
    """Training points ``{r̂, r, x_k, x_{k+1}, A_k, B_k}`` of Algorithm 1.

    Attributes
    ----------
    x, x_next : ndarray, shape (N, n)
        States and successors.
    A : ndarray, shape (N, n, n)
        ``∂x+/∂x`` at each point.
    B : ndarray, shape (N, n, m)
        ``∂x+/∂u`` at each point.
    r_metric : ndarray, shape (N, l)
        Parameter at which the network is evaluated (``r̂``).
    r_plant : ndarray, shape (N, l)
        Parameter of the plant that produced ``x+, A, B`` (``r``).
    u : ndarray, shape (N, m)
        Inputs.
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

    FIELDS = ("x", "x_next", "A", "B", "r_metric", "r_plant", "u", "beta")

    def __len__(self):
        return self.x.shape[0]

    def packed(self) -> np.ndarray:
        """Columns ``[x; x+; vec A; vec B; r̂; β]`` (CasADi's column-major vec).

        Returns
        -------
        ndarray, shape (2n + n² + nm + l + 1, N)
        """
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
                              for f in self.FIELDS])


def points_data(model: Model, X, U, R_plant, R_metric, beta) -> tuple:
    """Training points at given ``(x, u, r, r̂)``, transitions leaving the box dropped.

    Parameters
    ----------
    model : Model
        The plant.
    X, U, R_plant, R_metric : ndarray
        States, inputs, plant parameters and metric parameters, one row each.
    beta : float or ndarray
        Rate required at these points (one value, or one per row).

    Returns
    -------
    data : TrainingData
        The points whose successor stays in the state box.
    dropped : int
        Number of points whose successor leaves the state box.
    """
    X, U, R_plant, R_metric = (np.atleast_2d(np.asarray(v, dtype=float))
                               for v in (X, U, R_plant, R_metric))
    xn, A, B = linearise_batch(model, X, U, R_plant)
    keep = in_state_box(model, xn)
    b = np.broadcast_to(np.asarray(beta, dtype=float), (X.shape[0],))
    data = TrainingData(X[keep], xn[keep], A[keep], B[keep], R_metric[keep], R_plant[keep],
                        U[keep], b[keep].copy())
    return data, int((~keep).sum())


def _empty_data(model: Model) -> TrainingData:
    n, m, l = model.n, model.m, model.l
    return TrainingData(np.zeros((0, n)), np.zeros((0, n)), np.zeros((0, n, n)),
                        np.zeros((0, n, m)), np.zeros((0, l)), np.zeros((0, l)),
                        np.zeros((0, m)), np.zeros(0))


def grid_data(model: Model, settings: TrainingSettings) -> tuple:
    """The initial grid of Algorithm 1 (nominal points, then robust pairs).

    Parameters
    ----------
    model : Model
        The plant.
    settings : TrainingSettings
        Grid sizes and rates (``None`` sizes are resolved for the model).

    Returns
    -------
    data : TrainingData
        Nominal points first, then the cross-parameter points pair by pair.
    dropped : int
        Points dropped because their successor leaves the state box.
    """
    s = settings.resolved(model)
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


def face_data(model: Model, X, R_plant, R_metric, beta) -> TrainingData:
    """Points whose successor lies exactly on a face of the state box.

    For each row ``(x, r, r̂)`` and each face ``x+_i = b`` (``b`` the lower or
    upper bound of state ``i``), the least-norm input ``u = g_iᵀ (b − f_i) /
    ‖g_i‖²`` with ``g_i`` the ``i``-th row of ``g(r, x)``. A point is kept when
    ``g_i ≠ 0``, ``u`` lies in the input box and the other successor
    components lie in the state box; its ``x+_i`` is set to ``b`` exactly.

    Parameters
    ----------
    model : Model
        The plant.
    X, R_plant, R_metric : ndarray
        States, plant parameters and metric parameters, one row each
        (duplicate rows are removed first).
    beta : float or ndarray
        Rate required at each row.

    Returns
    -------
    TrainingData
        The face points, face by face (lower then upper bound, state by state).
    """
    n, m, l = model.n, model.m, model.l
    X, R_plant, R_metric = (np.atleast_2d(np.asarray(v, dtype=float))
                            for v in (X, R_plant, R_metric))
    b = np.broadcast_to(np.asarray(beta, dtype=float), (X.shape[0],))
    rows = np.unique(np.hstack([X, R_plant, R_metric, b[:, None]]), axis=0)
    if rows.shape[0] == 0:
        return _empty_data(model)
    X, Rp = rows[:, :n], rows[:, n:n + l]
    Rm, b = rows[:, n + l:n + 2 * l], rows[:, -1]
    f, _, G = linearise_batch(model, X, np.zeros((X.shape[0], m)), Rp)
    xb, ub = model.state_box, model.input_box
    out = _empty_data(model)
    for i in range(n):
        g = G[:, i, :]
        gg = np.einsum("ij,ij->i", g, g)
        ok = gg > 1e-14 * max(1.0, float(gg.max(initial=0.0)))
        for bound in xb[i]:
            U = np.zeros((X.shape[0], m))
            U[ok] = g[ok] * ((bound - f[ok, i]) / gg[ok])[:, None]
            keep = ok & np.all((U >= ub[:, 0]) & (U <= ub[:, 1]), axis=1)
            if not keep.any():
                continue
            xn, A, B = linearise_batch(model, X[keep], U[keep], Rp[keep])
            xn[:, i] = bound
            inside = in_state_box(model, xn)
            k = np.flatnonzero(keep)[inside]
            out = out.concat(TrainingData(X[k], xn[inside], A[inside], B[inside], Rm[k],
                                          Rp[k], U[k], b[k].copy()))
    return out


class _InterruptFlag:
    """Turns the first Ctrl-C (SIGINT) or SIGTERM during training into a flag.

    Inside IPOPT a ``KeyboardInterrupt`` raised in a Python callback is turned
    into an evaluation failure by CasADi, and one raised inside CasADi's own
    code can be lost; so while training runs in the main thread the first
    SIGINT only sets this flag (the callbacks then stop IPOPT and ``train``
    raises ``KeyboardInterrupt`` after its checkpoint). A second SIGINT raises
    at once, and so does the first one inside :meth:`raising` (Python code
    outside IPOPT, such as the verifier's branch and bound, which may run for
    minutes). The ``KeyboardInterrupt`` that ``train`` raises carries the
    signal's number as ``signum`` (the command line exits 128 + signum).
    """

    _SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.set = False
        self.signum = None
        self._previous = {}
        self._raise_now = False

    def _handler(self, signum, frame):
        if self.set or self._raise_now:
            self.set, self.signum = True, self.signum or signum
            raise self.interrupt()
        self.set, self.signum = True, signum

    @contextlib.contextmanager
    def raising(self):
        """A block in which the first signal raises ``KeyboardInterrupt`` at once."""
        self._raise_now = True
        try:
            if self.set:
                raise self.interrupt()
            yield
        finally:
            self._raise_now = False

    def interrupt(self) -> KeyboardInterrupt:
        """The exception to raise, with ``signum`` set."""
        exc = KeyboardInterrupt()
        exc.signum = self.signum or signal.SIGINT
        return exc

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in self._SIGNALS:
                try:
                    self._previous[s] = signal.signal(s, self._handler)
                except (ValueError, OSError):
                    pass
        return self

    def __exit__(self, *exc):
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}
        return False


def _distinct_rows(Z) -> tuple:
    """The distinct rows of ``Z`` in lexicographic order, where each row is, and counts.

    Returns ``(distinct, inverse, counts)`` with ``distinct[inverse] == Z``
    (``np.unique(Z, axis=0, ...)``'s answer, by one ``lexsort``: about 17×
    faster on the check's 620 000 rows).
    """
    Z = np.asarray(Z, dtype=float)
    if len(Z) == 0:
        return Z, np.zeros(0, dtype=np.intp), np.zeros(0, dtype=np.intp)
    order = np.lexsort(Z.T[::-1])
    Zs = Z[order]
    first = np.ones(len(Z), dtype=bool)
    first[1:] = np.any(Zs[1:] != Zs[:-1], axis=1)
    group = np.cumsum(first) - 1
    inverse = np.empty(len(Z), dtype=np.intp)
    inverse[order] = group
    return Zs[first], inverse, np.bincount(group)


class _BatchLoss:
    """Residuals, loss, gradient and Gauss–Newton Hessian over all points.

    One NumPy forward pass evaluates the network at the distinct ``(x, r̂)``
    among the ``N`` states and the ``N`` successors at once; the backward pass
    computes the Jacobian rows of the active residuals only. A diagonal hinge
    is one residual per distinct evaluation, weighted by the square root of
    its number of uses, so that the loss, its gradient and ``JᵀJ`` are those
    of one hinge per state and per successor. The last two ``θ`` are cached.
    """

    def __init__(self, network: MetricNetwork, data: TrainingData, epsilon: float,
                 flag: _InterruptFlag | None = None, diagonal_floor: float = 0.0,
                 diagonal_weight: float = 1.0, weight_decay: float = 0.0):
        self.flag = flag or _InterruptFlag()
        self.decay = float(weight_decay)  # λ of the ridge term ½ λ ‖θ‖²
        self.net = network
        self.n, self.m = network.n, network.m
        self.floor, self.floor_weight = float(diagonal_floor), float(diagonal_weight)
        self.diag = np.array(network._diag_index())  # L_kk among the outputs
        self.N = len(data)
        self.P = network.n_weights
        self.target = 2.0 * epsilon
        self.epsilon = epsilon
        lo = np.concatenate([network.x_box[:, 0], network.r_box[:, 0]])
        hi = np.concatenate([network.x_box[:, 1], network.r_box[:, 1]])
        Z = np.vstack([np.hstack([data.x, data.r_metric]),
                       np.hstack([data.x_next, data.r_metric])])
        Z = (Z - lo) * (2.0 / (hi - lo)) - 1.0
        # the network is evaluated once per distinct (x, r̂): grid points that differ only
        # in u or in the plant's r share their state's evaluation (a third of 2N on the
        # paper's grid); a diagonal hinge counts once per use, by the weight √(uses)
        self.Z, inverse, uses = _distinct_rows(Z)
        self.at_x, self.at_next = inverse[:self.N], inverse[self.N:]
        self.floor_scale = self.floor_weight * np.sqrt(uses)[:, None]
        self.A, self.B = data.A, data.B
        self.omb = (1.0 - data.beta)[:, None, None]
        self.tril = np.tril_indices(self.n)
        sizes = network.sizes
        self.layout, k = [], 0
        for a, o in zip(sizes[:-1], sizes[1:], strict=True):
            self.layout.append((k, k + a * o, a, o))
            k += a * o + o
        self._cache = {}
        self._order = []
        self.best = None  # (loss, θ) of the best iterate IPOPT reported
        self.evaluations = 0
        self.jacobians = 0
        self.seconds = 0.0
        self.product_seconds = 0.0  # forming JᵀJ for the Gauss–Newton Hessian

    @property
    def interrupted(self) -> bool:
        return self.flag.set

    @interrupted.setter
    def interrupted(self, value: bool):
        self.flag.set = bool(value)

    # ---- forward ----
    def _weights(self, theta):
        return [(theta[w:b].reshape(o, a, order="F"), theta[b:b + o])
                for w, b, a, o in self.layout]

    def _evaluate(self, theta):
        key = theta.tobytes()
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        t0 = time.perf_counter()
        self.evaluations += 1
        n, m, N = self.n, self.m, self.N
        Ws = self._weights(theta)
        hs = [self.Z]
        h = self.Z
        for i, (W, b) in enumerate(Ws):
            h = h @ W.T + b
            if i < len(Ws) - 1:
                h = np.tanh(h)
                hs.append(h)
        rows, cols = self.tril
        L = np.zeros((h.shape[0], n, n))
        L[:, rows, cols] = h[:, :rows.size]
        M = L @ np.swapaxes(L, 1, 2)
        M[:, range(n), range(n)] += self.net.m_floor
        K = h[self.at_x, rows.size:rows.size + m * n].reshape(N, m, n)
        Phi = self.A + self.B @ K
        Om = self.omb * M[self.at_x] - np.swapaxes(Phi, 1, 2) @ M[self.at_next] @ Phi
        Om = 0.5 * (Om + np.swapaxes(Om, 1, 2))
        t = self.target
        if n == 1:
            lam = Om[:, 0, 0]
            aux = None
        elif n == 2:
            a, bb, c = Om[:, 0, 0], Om[:, 0, 1], Om[:, 1, 1]
            s = np.sqrt(0.25 * (a - c) ** 2 + bb ** 2 + 1e-12)
            lam = 0.5 * (a + c) - s
            aux = (a, bb, c, s)
        else:
            # a non-finite Ω (weights that overflow) gives NaN, as the closed forms do,
            # for IPOPT to cut its step back (LAPACK would raise)
            finite = np.all(np.isfinite(Om), axis=(1, 2))
            w, V = np.linalg.eigh(np.where(finite[:, None, None], Om, 0.0))
            lam = np.where(finite, w[:, 0], np.nan)
            aux = V[:, :, 0]  # unit eigenvector of λ_min: ∂λ_min/∂Ω = v vᵀ
        res = np.maximum(0.0, t - lam)[:, None]  # one hinge per point
        # hinge on L's diagonal at every distinct x and x+: keeps L Lᵀ off 0
        floor = (self.floor_scale * np.maximum(0.0, self.floor - h[:, self.diag])
                 if self.floor > 0 else np.zeros((h.shape[0], 0)))
        out = {"res": res, "lam": lam, "hs": hs, "L": L, "M": M, "Phi": Phi, "aux": aux,
               "Ws": Ws, "floor": floor}
        self._cache[key] = out
        self._order.append(key)
        if len(self._order) > 2:
            old = self._order.pop(0)
            self._cache.pop(old, None)
        self.seconds += time.perf_counter() - t0
        return out

    def residuals(self, theta) -> np.ndarray:
        return self._evaluate(theta)["res"]

    def loss(self, theta) -> float:
        """``½‖r‖²`` over the contraction and the diagonal hinges, plus ``½ λ ‖θ‖²``."""
        ev = self._evaluate(theta)
        r, q = ev["res"].ravel(), ev["floor"].ravel()
        return 0.5 * float(r @ r) + 0.5 * float(q @ q) + self.ridge(theta)

    def ridge(self, theta) -> float:
        """The ridge term ``½ λ ‖θ‖²`` (0 without weight decay)."""
        return 0.5 * self.decay * float(theta @ theta) if self.decay else 0.0

    def satisfied(self, theta) -> np.ndarray:
        """Mask of the points with ``λ_min(Ω) ≥ ε``."""
        return self._evaluate(theta)["lam"] >= self.epsilon

    def done(self, theta) -> bool:
        """Whether every point has ``λ_min(Ω) ≥ ε`` (the solve's stopping test)."""
        return bool(np.all(self.satisfied(theta)))

    # ---- backward ----
    def _output_gradients(self, ev):
        """Active residuals and ``∂r/∂(network outputs)`` at ``x`` and ``x+``.

        Returns ``((rx, rn), r_a, delta)``: residual ``k`` depends on the network
        rows ``rx[k]`` (its state) and ``rn[k]`` (its successor, zero ``delta``
        for a diagonal hinge) of the distinct evaluations, ``delta`` is
        ``(2R, outputs)`` (the ``rx`` half, then the ``rn`` half).
        """
        n = self.n
        res = ev["res"]
        pi = np.flatnonzero(res[:, 0] > 0)
        R = pi.size
        G = np.zeros((R, n, n))  # d residual / d Ω (symmetric)
        if R:
            if n == 1:
                G[:, 0, 0] = -1.0
            elif n == 2:
                a, bb, c, s = (v[pi] for v in ev["aux"])
                G[:, 0, 0] = -(0.5 - 0.25 * (a - c) / s)
                G[:, 1, 1] = -(0.5 + 0.25 * (a - c) / s)
                G[:, 0, 1] = G[:, 1, 0] = 0.5 * bb / s
            else:
                v = ev["aux"][pi]
                G = -(v[:, :, None] * v[:, None, :])
        M, L, Phi = ev["M"], ev["L"], ev["Phi"]
        rx, rn = self.at_x[pi], self.at_next[pi]
        Mn = M[rn]
        Lx, Ln = L[rx], L[rn]
        Ph = Phi[pi]
        G_M = self.omb[pi] * G
        G_Mn = -(Ph @ G @ np.swapaxes(Ph, 1, 2))
        G_K = np.swapaxes(self.B[pi], 1, 2) @ (-2.0 * (Mn @ Ph @ G))
        rows, cols = self.tril
        delta = np.zeros((2 * R, rows.size + self.m * n))
        delta[:R, :rows.size] = (2.0 * (G_M @ Lx))[:, rows, cols]
        delta[:R, rows.size:] = G_K.reshape(R, self.m * n)  # R = 0: no active residual
        delta[R:, :rows.size] = (2.0 * (G_Mn @ Ln))[:, rows, cols]
        return self._with_floor(ev, (rx, rn), res[pi, 0], delta)

    def _with_floor(self, ev, rows, r_a, delta):
        """Append the active diagonal hinges ``w·max(0, c − L_kk)`` to the residual rows."""
        qi, di = np.nonzero(ev["floor"] > 0)
        if qi.size == 0:
            return rows, r_a, delta
        R = rows[0].size
        dq = np.zeros((qi.size, delta.shape[1]))
        dq[np.arange(qi.size), self.diag[di]] = -self.floor_scale[qi, 0]
        delta = np.vstack([delta[:R], dq, delta[R:], np.zeros_like(dq)])
        rows = (np.concatenate([rows[0], qi]), np.concatenate([rows[1], qi]))
        return rows, np.concatenate([r_a, ev["floor"][qi, di]]), delta

    def jacobian(self, theta):
        """Active residuals ``r_a`` and their Jacobian ``J_a`` (rows, P)."""
        ev = self._evaluate(theta)
        if "J" in ev:
            return ev["r_a"], ev["J"]
        t0 = time.perf_counter()
        self.jacobians += 1
        (rx, rn), r_a, delta = self._output_gradients(ev)
        R = rx.size
        J = np.empty((R, self.P))
        hs, Ws = ev["hs"], ev["Ws"]
        for k in range(len(Ws) - 1, -1, -1):
            w, b, a, o = self.layout[k]
            hx, hn = hs[k][rx], hs[k][rn]
            # ∂r/∂W = hx δxᵀ + hn δnᵀ, one (a, 2) @ (2, o) product per row, written into
            # J's view (W is stored column-major (o, a))
            np.matmul(np.stack([hx, hn], axis=2), np.stack([delta[:R], delta[R:]], axis=1),
                      out=J[:, w:b].reshape(R, a, o))
            J[:, b:b + o] = delta[:R] + delta[R:]
            if k > 0:
                hcat = np.concatenate([hx, hn])
                delta = (delta @ Ws[k][0]) * (1.0 - hcat * hcat)
        ev["r_a"], ev["J"] = r_a, J
        self.seconds += time.perf_counter() - t0
        return r_a, J

    def gradient(self, theta) -> np.ndarray:
        """``∇ (½‖r‖² + ½ λ ‖θ‖²) = J_aᵀ r_a + λ θ``."""
        g = self._hinge_gradient(theta)
        return g + self.decay * theta if self.decay else g

    def _hinge_gradient(self, theta) -> np.ndarray:
        """``∇ ½‖r‖² = J_aᵀ r_a`` by one backward pass (no Jacobian formed)."""
        ev = self._evaluate(theta)
        if "J" in ev:
            return ev["J"].T @ ev["r_a"]
        if "g" in ev:
            return ev["g"]
        t0 = time.perf_counter()
        (rx, rn), r_a, delta = self._output_gradients(ev)
        delta *= np.concatenate([r_a, r_a])[:, None]
        g = np.zeros(self.P)
        hs, Ws = ev["hs"], ev["Ws"]
        for k in range(len(Ws) - 1, -1, -1):
            w, b, a, o = self.layout[k]
            hcat = np.concatenate([hs[k][rx], hs[k][rn]])
            g[w:b] = (hcat.T @ delta).ravel()
            g[b:b + o] = delta.sum(axis=0)
            if k > 0:
                delta = (delta @ Ws[k][0]) * (1.0 - hcat * hcat)
        ev["g"] = g
        self.seconds += time.perf_counter() - t0
        return g


class _OracleCallback(ca.Callback):
    """A CasADi Callback on the loss oracle with fixed input and output sparsities.

    IPOPT calls it through :meth:`eval_buffer`: the inputs are read from, and
    the outputs written into, CasADi's own nonzero buffers, so no ``DM`` is
    built per call (building the Gauss–Newton Hessian's ``DM`` cost more than
    computing it). Subclasses implement ``_eval(args) -> list``: NumPy
    nonzeros in, each output's nonzeros (column-major) out.
    """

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

    def has_eval_buffer(self):
        return True

    def _guarded(self, args):
        # after a Ctrl-C the values are still computed (so that IPOPT sees no failure
        # and prints nothing); the iteration callback then asks IPOPT to stop
        try:
            return self._eval(args)
        except KeyboardInterrupt:
            self.oracle.interrupted = True
            return self._eval(args)

    def eval_buffer(self, arg, res):
        args = [np.frombuffer(a, dtype=np.float64).copy() if a is not None else np.zeros(0)
                for a in arg]
        for buf, value in zip(res, self._guarded(args), strict=True):
            if buf is not None:
                np.frombuffer(buf, dtype=np.float64)[:] = np.ravel(value)
        return 0


class _Loss(_OracleCallback):
    """``θ -> ½‖r(θ)‖²`` (the NLP's objective expression)."""

    def __init__(self, oracle, P):
        super().__init__("loss", oracle, P, [ca.Sparsity.dense(P, 1)], [ca.Sparsity.dense(1, 1)])

    def _eval(self, args):
        return [self.oracle.loss(args[0])]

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

    def _eval(self, args):
        return [self.oracle.gradient(args[0])]


class _Gradient(_OracleCallback):
    """``θ -> (f, ∇f)``."""

    def __init__(self, oracle, P):
        super().__init__("grad_f", oracle, P,
                         [ca.Sparsity.dense(P, 1), ca.Sparsity.dense(0, 1)],
                         [ca.Sparsity.dense(1, 1), ca.Sparsity.dense(P, 1)])

    def _eval(self, args):
        return [self.oracle.loss(args[0]), self.oracle.gradient(args[0])]


def _gauss_newton_upper(J, index, diagonal, mu, sigma):
    """Nonzeros of ``σ (Jᵀ J + μ I)``'s upper triangle, column by column."""
    if J.shape[0]:
        v = blas.dsyrk(1.0, J.T, trans=0, lower=0).ravel(order="F")[index]
    else:
        v = np.zeros(index.size)
    v[diagonal] += mu
    v *= sigma
    return v


class _GaussNewtonHessian(_OracleCallback):
    """``hess_lag`` as ``σ (J_aᵀ J_a + μ I)``'s upper triangle; ``n_p`` parameters."""

    def __init__(self, oracle, P, n_p):
        super().__init__("hess_lag", oracle, P,
                         [ca.Sparsity.dense(P, 1), ca.Sparsity.dense(n_p, 1),
                          ca.Sparsity.dense(1, 1), ca.Sparsity.dense(0, 1)],
                         [ca.Sparsity.upper(P)])
        r, c = np.tril_indices(P)
        self.index = c + r * P  # upper triangle, column by column, of a Fortran array
        self.diagonal = np.flatnonzero(r == c)

    def _upper(self, J, mu, sigma):
        """:func:`_gauss_newton_upper`, its time added to the oracle's ``product_seconds``."""
        t0 = time.perf_counter()
        v = _gauss_newton_upper(J, self.index, self.diagonal, mu, sigma)
        self.oracle.product_seconds += time.perf_counter() - t0
        return v


class _Hessian(_GaussNewtonHessian):
    """Gauss–Newton Hessian ``σ (J_aᵀ J_a + (μ + λ) I)`` (``μ``: Levenberg–Marquardt)."""

    def __init__(self, oracle, P, damping):
        super().__init__(oracle, P, 0)
        self.mu = float(damping)
        self.last = None
        self.evaluations = oracle.evaluations

    def _eval(self, args):
        theta, sigma = args[0], float(args[2][0])
        oracle = self.oracle
        r, J = oracle.jacobian(theta)
        f = 0.5 * float(r @ r) + oracle.ridge(theta)
        trials = oracle.evaluations - self.evaluations
        self.evaluations = oracle.evaluations
        if self.last is not None:
            theta0, f0, g0, J0 = self.last
            d = theta - theta0
            Jd = J0 @ d
            predicted = -(float(g0 @ d) + 0.5 * float(Jd @ Jd)
                          + (0.5 * oracle.decay * float(d @ d) if oracle.decay else 0.0))
            rho = (f0 - f) / predicted if predicted > 0 else 0.0
            if trials >= 3 or rho < 0.25:  # IPOPT had to cut the step back: damp more
                self.mu = min(self.mu * 4.0, 1e6)
            elif trials <= 1 and rho > 0.75:  # the full step was good: damp less
                self.mu = max(self.mu / 3.0, 1e-10)
        self.last = (theta, f, oracle.gradient(theta), J)
        return [self._upper(J, self.mu + oracle.decay, sigma)]


class _ProxGradient(_OracleCallback):
    """``(θ, p) -> (f, ∇f)`` of the proximal loss ``½‖r‖² + μ/2 ‖θ − θ_k‖²``, ``p = [θ_k; μ]``."""

    def __init__(self, oracle, P):
        super().__init__("grad_f", oracle, P,
                         [ca.Sparsity.dense(P, 1), ca.Sparsity.dense(P + 1, 1)],
                         [ca.Sparsity.dense(1, 1), ca.Sparsity.dense(P, 1)])

    def _eval(self, args):
        theta, p = args[0], args[1]
        step = theta - p[:-1]
        return [self.oracle.loss(theta) + 0.5 * p[-1] * float(step @ step),
                self.oracle.gradient(theta) + p[-1] * step]


class _ProxHessian(_GaussNewtonHessian):
    """Gauss–Newton Hessian ``σ (J_aᵀ J_a + (μ + λ) I)`` of the proximal loss (``λ``: the ridge)."""

    def __init__(self, oracle, P):
        super().__init__(oracle, P, P + 1)

    def _eval(self, args):
        _, J = self.oracle.jacobian(args[0])
        return [self._upper(J, float(args[1][-1]) + self.oracle.decay, float(args[2][0]))]


def _stalled(history, window: int) -> bool:
    """Whether the last value is above 90 % of the one ``window`` entries before it."""
    return len(history) > window and history[-1] > 0.9 * history[-1 - window]


class _Iteration(ca.Callback):
    """IPOPT's iteration callback: stops once every training point is satisfied."""

    def __init__(self, oracle, P, monitor):
        ca.Callback.__init__(self)
        self.oracle, self.P, self.monitor = oracle, P, monitor
        self.history, self.stalled = [], False
        self.construct("iteration", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.dense(1, 1)
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.P, 1)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        if self.oracle.interrupted:
            return [1]
        try:
            theta = arg[0].full().ravel()
            sat = self.oracle.satisfied(theta)
            f = float(arg[1])
            if np.isfinite(f) and (self.oracle.best is None or f < self.oracle.best[0]):
                self.oracle.best = (f, theta.copy())
            self.monitor(f, sat)
            # the hinges' part: the ridge term (weight decay) does not fall to 0, the hinges do
            self.history.append(f - self.oracle.ridge(theta))
            stalled = _stalled(self.history, _STALL_WINDOW)
            if stalled:
                self.stalled = True
            return [1 if self.oracle.done(theta) or stalled else 0]
        except KeyboardInterrupt:
            self.oracle.interrupted = True
            return [1]


@dataclass
class RoundLog:
    """What one training round did.

    Attributes
    ----------
    round : int
        Round number, from 1.
    points : int
        Training points in this round.
    iterations : int
        IPOPT iterations.
    seconds : float
        Wall time of the round (solve and check).
    loss : float
        Final loss (the ridge term of ``weight_decay`` included).
    fraction_satisfied : float
        Fraction of training points with ``λ_min(Ω) ≥ ε``.
    status : str
        IPOPT's return status (``"Satisfied"`` when no solve was needed).
    check_points : int
        Points checked after the solve.
    violations : int
        Checked points below ``β + beta_margin/2`` (the check passes at 0).
    worst_check_rate : float
        Smallest margin ``rate − (β + beta_margin)`` found by the check.
    added : int
        Counterexamples added to the training set for the next round.
    solve_seconds : float
        Wall time of the IPOPT solve.
    evaluation_seconds : float
        Part of it spent in the batch forward and backward passes.
    product_seconds : float
        Part of it spent forming the Gauss–Newton matrix ``JᵀJ`` (BLAS
        ``dsyrk``); the rest is IPOPT's own work (its linear solves with
        MUMPS, the line search) and the callbacks' overhead.
    external_added : int
        Points added from the ``counterexamples`` callable.
    verifier_added : int
        Points added from the ``verifier`` callable (called only when the round
        had converged on everything else).
    rated_again : int
        Check points rated with the float32 screen and again in float64
        (``TrainingSettings.screen_check``): those near a decision, or every
        point of a check set where more than a quarter were near one or where
        the screen disagreed.
    screen_fallbacks : int
        Check sets where the screen disagreed with float64 (a rating too far
        from the screen's, or a non-finite one on one side only) and every
        point was rated in float64.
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
    solve_seconds: float = 0.0
    evaluation_seconds: float = 0.0
    product_seconds: float = 0.0
    external_added: int = 0
    verifier_added: int = 0
    rated_again: int = 0
    screen_fallbacks: int = 0


@dataclass
class TrainingResult:
    """Trained weights and how they were obtained.

    Attributes
    ----------
    weights : ndarray
        Flat weight vector ``θ``.
    rounds : list of RoundLog
        One log per round.
    seconds : float
        Total wall time.
    points : int
        Training points in the last round.
    dropped : int
        Initial grid points dropped because ``x+`` leaves the state box.
    converged : bool
        Whether the last round left no check or training point below
        ``β + beta_margin/2``, the ``counterexamples`` callable had nothing
        to add, and neither had the ``verifier`` (if given).
    settings : dict
        The resolved settings.
    state : dict
        The final state (as given to ``checkpoint``).
    """

    weights: np.ndarray
    rounds: list
    seconds: float
    points: int
    dropped: int
    converged: bool
    settings: dict = field(default_factory=dict)
    state: dict = field(default_factory=dict)

    @property
    def solver_status(self) -> str:
        """IPOPT status of the last round."""
        return self.rounds[-1].status if self.rounds else ""

    def log(self) -> dict:
        """The training log as the run saves it (``training_log.json``), plain data.

        Returns
        -------
        dict
            ``rounds`` (one dict per round), ``seconds``, ``points``,
            ``dropped``, ``converged``, ``solver_status`` and ``settings``.
        """
        return {"rounds": [asdict(r) for r in self.rounds], "seconds": self.seconds,
                "points": self.points, "dropped": self.dropped, "converged": self.converged,
                "solver_status": self.solver_status, "settings": self.settings}


def _check_sets(model: Model, s: TrainingSettings) -> list:
    """Linearised points for the counterexample search, none on the held-out grid.

    Random points in the boxes, random points on their faces and corners (each
    coordinate snapped to a bound with probability 0.3: the hardest points of a
    plant often lie there), a lattice with ``2 k − 1`` points per direction
    (the training nodes and the midpoints between them) and the face points of
    that lattice. For the robust condition, the same for ``(x, u)`` (snapping
    with probability 0.5) with every ordered pair of a ``(r̂, r)`` lattice of
    ``robust_r_count + 3`` points per direction, which includes the parameter
    box's corners. All drawn from ``default_rng(seed)``, once; transitions
    leaving the state box are left out.
    """
    rng = np.random.default_rng(s.seed)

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
    beta = s.beta + s.beta_margin
    sets = [points_data(model, X, U, R, R, beta)[0]]
    if s.face_points:
        Xl, Rl = grid_product(box_grid(xb, 2 * s.x_count - 1), box_grid(rb, 2 * s.r_count - 1))
        sets.append(face_data(model, Xl, Rl, Rl, beta))
    if s.beta_relaxed is not None:
        Rg = box_grid(rb, s.robust_r_count + 3)
        pairs = [(a, b) for a in Rg for b in Rg if np.any(a != b)]
        x_check = s.robust_check_x_count or 2 * s.robust_x_count - 1
        XU = grid_product(box_grid(xb, x_check), box_grid(ub, 2 * s.u_count - 1))
        Xr = np.vstack([uniform(xb, N), uniform(xb, N, 0.5)])
        Ur = np.vstack([uniform(ub, N), uniform(ub, N, 0.5)])
        Rp = np.vstack([uniform(rb, N), uniform(rb, N, 0.5)])
        Rm = np.vstack([uniform(rb, N), uniform(rb, N, 0.5)])
        beta = s.beta_relaxed + s.beta_margin
        parts = [points_data(model, Xr, Ur, Rp, Rm, beta)[0]]
        # the lattice: the plant's transition depends on r only, so linearise it once per r
        K = len(XU[0])
        plant = {}
        for r in Rg:
            xn, A, B = linearise_batch(model, XU[0], XU[1], np.tile(r, (K, 1)))
            keep = in_state_box(model, xn)
            plant[tuple(r)] = (keep, xn[keep], A[keep], B[keep])
        for a, b in pairs:
            keep, xn, A, B = plant[tuple(b)]
            k = int(keep.sum())
            parts.append(TrainingData(XU[0][keep], xn, A, B, np.tile(a, (k, 1)),
                                      np.tile(b, (k, 1)), XU[1][keep], np.full(k, beta)))
        sets.append(_concat_all(parts))
    return sets


def _distinct_states(data: TrainingData) -> tuple:
    """:func:`_distinct_rows` of the points' ``[x, r̂]`` (what :func:`_rates` needs)."""
    return _distinct_rows(np.hstack([data.x, data.r_metric]))


def _check_distinct(check_sets: list) -> list:
    """:func:`_distinct_states` of each check set (fixed for a training: computed once)."""
    return [_distinct_states(part) for part in check_sets]


def _concat_all(parts: list) -> TrainingData:
    """All the point sets of ``parts`` in order (one copy per field)."""
    return TrainingData(*[np.concatenate([getattr(d, f) for d in parts])
                          for f in TrainingData.FIELDS])


def _rates(batch, data: TrainingData, chunk: int = 200_000, distinct=None,
           kernel=None) -> np.ndarray:
    """Contraction rate at linearised points (see :mod:`ccm_casadi.rates`).

    The network is evaluated once per distinct ``(x, r̂)`` (on the check's
    robust lattice, 26 580 for 620 307 points), then at every successor.
    ``distinct`` is ``_distinct_rows`` of ``[x, r̂]`` when already known.
    ``kernel(M, M+, A, B, K)`` gives the rates (default: :func:`_rates_2x2`
    for two states, else :func:`point_rates`; the screen uses
    :func:`_screen_rates`).
    """
    if not len(data):
        return np.empty(0)
    n = data.x.shape[1]
    distinct, at_x, _ = _distinct_states(data) if distinct is None else distinct
    parts = [batch(distinct[s:s + chunk, :n], distinct[s:s + chunk, n:])
             for s in range(0, len(distinct), chunk)]
    M_all = np.concatenate([p[0] for p in parts])
    K_all = np.concatenate([p[1] for p in parts])
    out = np.empty(len(data))
    for s in range(0, len(data), chunk):
        sl = slice(s, s + chunk)
        M, K = M_all[at_x[sl]], K_all[at_x[sl]]
        Mn, _ = batch(data.x_next[sl], data.r_metric[sl])
        if kernel is not None:
            out[sl] = kernel(M, Mn, data.A[sl], data.B[sl], K)
        else:
            out[sl] = (_rates_2x2(M, Mn, data.A[sl], data.B[sl], K) if M.shape[1] == 2
                       else point_rates(M, Mn, data.A[sl], data.B[sl], K))
    return out


def _entries(X) -> list:
    """The ``(N,)`` entries ``X[:, i, j]`` of a stack of matrices, as nested lists."""
    return [[X[:, i, j] for j in range(X.shape[2])] for i in range(X.shape[1])]


def _screen_rates(M, Mn, A, B, K) -> np.ndarray:
    """``1 − λ_max(Φᵀ M+ Φ, M)`` for the float32 screen (:func:`_margins`), ``n ≤ 3``.

    The products are written entry by entry over the batch (NumPy's stacked
    ``matmul`` of 2×2 and 3×3 matrices costs far more than the arithmetic), and
    the largest root of ``det(S − λ M) = 0``, i.e. of the characteristic
    polynomial ``λⁿ − c₁ λⁿ⁻¹ + …`` of ``W = M⁻¹ S``, is taken in closed form
    (for ``n = 3`` by the trigonometric solution of the depressed cubic; its
    roots are real since the pencil is symmetric-definite). A root of
    multiplicity ``k`` is then found to about ``ε^(1/k)`` of its size, 1e-5 at
    worst: far inside the screen's tolerance, and every decision is taken on the
    float64 rates anyway. ``n > 3``: :func:`point_rates`.
    """
    n, m = M.shape[1], B.shape[2]
    if n > 3:
        return point_rates(M, Mn, A, B, K)
    a, b, k, mn = _entries(A), _entries(B), _entries(K), _entries(Mn)
    phi = [[a[i][j] + sum(b[i][q] * k[q][j] for q in range(m)) for j in range(n)]
           for i in range(n)]
    t = [[sum(mn[i][q] * phi[q][j] for q in range(n)) for j in range(n)] for i in range(n)]
    s = [[sum(phi[q][i] * t[q][j] for q in range(n)) for j in range(n)] for i in range(n)]
    mm = _entries(M)
    with np.errstate(all="ignore"):
        if n == 1:
            return 1.0 - s[0][0] / mm[0][0]
        if n == 2:
            return 1.0 - _largest_root_2x2(mm, s)
        sym = [[0.5 * (mm[i][j] + mm[j][i]) for j in range(3)] for i in range(3)]
        return 1.0 - _largest_cubic_root(_inverse_times(sym, s))


def _inverse_times(mm, s) -> list:
    """Entries of ``M⁻¹ S`` for 3×3 stacks (``M`` symmetric), by the adjugate."""
    adj = [[mm[(j + 1) % 3][(i + 1) % 3] * mm[(j + 2) % 3][(i + 2) % 3]
            - mm[(j + 1) % 3][(i + 2) % 3] * mm[(j + 2) % 3][(i + 1) % 3]
            for j in range(3)] for i in range(3)]
    det = sum(mm[0][q] * adj[q][0] for q in range(3))
    return [[sum(adj[i][q] * s[q][j] for q in range(3)) / det for j in range(3)]
            for i in range(3)]


def _largest_cubic_root(w) -> np.ndarray:
    """Largest eigenvalue of 3×3 stacks ``W`` whose eigenvalues are real (trigonometric)."""
    c1 = w[0][0] + w[1][1] + w[2][2]
    c2 = (w[0][0] * w[1][1] - w[0][1] * w[1][0] + w[0][0] * w[2][2] - w[0][2] * w[2][0]
          + w[1][1] * w[2][2] - w[1][2] * w[2][1])
    c3 = (w[0][0] * (w[1][1] * w[2][2] - w[1][2] * w[2][1])
          - w[0][1] * (w[1][0] * w[2][2] - w[1][2] * w[2][0])
          + w[0][2] * (w[1][0] * w[2][1] - w[1][1] * w[2][0]))
    # λ = y + c1/3: y³ + p y + q = 0
    p = c2 - c1 * c1 / 3.0
    q = -2.0 * c1 ** 3 / 27.0 + c1 * c2 / 3.0 - c3
    r = np.sqrt(np.maximum(-p / 3.0, 0.0))
    safe = np.where(r > 0, r, 1.0)
    cos3 = np.clip(-q / (2.0 * safe ** 3), -1.0, 1.0)
    root = c1 / 3.0 + np.where(r > 0, 2.0 * r * np.cos(np.arccos(cos3) / 3.0), 0.0)
    return np.where(np.isfinite(p) & np.isfinite(q), root, np.nan)  # r = NaN is not r = 0


def _rates_2x2(M, Mn, A, B, K) -> np.ndarray:
    """``1 − λ_max(Φᵀ M+ Φ, M)`` for 2×2 stacks by the closed-form generalised eigenvalue.

    ``det(S − λ M) = det M λ² − (s11 m22 + s22 m11 − 2 s12 m12) λ + det S``; ``M`` is
    positive definite by construction, so both roots are real (the discriminant
    is clipped at 0 against rounding).
    """
    Phi = A + B @ K
    S = np.swapaxes(Phi, 1, 2) @ Mn @ Phi
    return 1.0 - _largest_root_2x2(_entries(M), _entries(S))


def _largest_root_2x2(mm, ss) -> np.ndarray:
    """Largest root of ``det(S − λ M) = 0`` from the entries of 2×2 stacks (symmetrised here)."""
    m11, m12, m22 = mm[0][0], 0.5 * (mm[0][1] + mm[1][0]), mm[1][1]
    s11, s12, s22 = ss[0][0], 0.5 * (ss[0][1] + ss[1][0]), ss[1][1]
    a = m11 * m22 - m12 * m12
    b = -(s11 * m22 + s22 * m11 - 2.0 * s12 * m12)
    c = s11 * s22 - s12 * s12
    disc = np.sqrt(np.maximum(b * b - 4.0 * a * c, 0.0))
    return (-b + disc) / (2.0 * a)


def _take(data: TrainingData, idx) -> TrainingData:
    return TrainingData(*[getattr(data, f)[idx] for f in TrainingData.FIELDS])


# float32 screening of the check (_margins): a margin within this of a decision is rated
# again in float64; the float32 network's margins differ from float64's by about 1e-6 on the
# paper example's check sets (measured), so this leaves a factor of about 1 000
_SCREEN_TOLERANCE = 1e-3
# above this fraction of points near a decision, rating them all in float64 is cheaper
_SCREEN_MAX_FRACTION = 0.25


@dataclass
class _ScreenTally:
    """How the float32 screen of the check went (:func:`_margins`), summed over its calls."""

    rated_again: int = 0  # points rated again in float64 (near a decision, or a whole set)
    fallbacks: int = 0    # check sets where the screen disagreed with float64


def _margins(batch, part: TrainingData, distinct=None, screen=None,
             tally: _ScreenTally | None = None) -> np.ndarray:
    """Rate minus the point's ``β`` at check points, exact wherever a decision depends on it.

    Without ``screen`` every margin is the float64 :func:`_rates`. With
    ``screen`` (the float32 :meth:`MetricNetwork.batch`, with the kernel
    :func:`_screen_rates`) every point is first rated with it; those whose
    screened margin is within ``_SCREEN_TOLERANCE`` of 0 or of the smallest
    screened margin are rated again in float64. :func:`_refine` only looks at
    margins ``≤ 0`` and at the smallest one, so it takes the float64 decisions
    as long as the screen's error stays below half the tolerance (for the
    smallest margin two points' errors add). That error is checked on the
    points rated twice only (it is assumed elsewhere): if any differs by more
    than a tenth of the tolerance, or more than ``_SCREEN_MAX_FRACTION`` of the
    points are near a decision, every point is rated in float64. A screened
    margin that is not finite counts as near a decision, and one that is finite
    where the float64 margin is not (or the other way round) as a disagreement.

    The margins rated again are float64 margins of a smaller batch, and NumPy's
    products can round a row differently in a batch of another size (one row
    is a matrix-vector product): they may differ from the whole set's float64
    margins in the last bit (1e-16). A decision moves only if a margin lies that
    close to 0 or to a boundary of its rounding to 1e-9; measured, six trainings
    gave the same weights to the bit with and without the screen.

    ``tally``, when given, counts the points rated again and the fallbacks.
    """
    tally = tally if tally is not None else _ScreenTally()

    def everywhere():
        return _rates(batch, part, distinct=distinct) - part.beta

    def everywhere_again(disagreed):
        tally.rated_again += len(part)
        tally.fallbacks += int(disagreed)
        return everywhere()

    if screen is None or not len(part):
        return everywhere()
    rough = _rates(screen, part, distinct=distinct, kernel=_screen_rates) - part.beta
    lowest = np.min(rough, where=np.isfinite(rough), initial=np.inf)
    # a margin that is not finite (NaN, ±inf) is near a decision
    near = np.flatnonzero(~(np.isfinite(rough) & (rough > max(0.0, lowest) + _SCREEN_TOLERANCE)))
    if near.size > _SCREEN_MAX_FRACTION * rough.size:
        return everywhere_again(False)  # cheaper than picking them out
    exact = _rates(batch, _take(part, near)) - part.beta[near]
    finite = np.isfinite(exact)
    if np.any(finite != np.isfinite(rough[near])) or np.any(
            np.abs(exact[finite] - rough[near][finite]) > 0.1 * _SCREEN_TOLERANCE):
        return everywhere_again(True)
    tally.rated_again += near.size
    rough[near] = exact
    return rough


def _refine(batch, check_sets, data: TrainingData, s: TrainingSettings,
            distinct=None, screen=None, tally: _ScreenTally | None = None) -> tuple:
    """The check after a solve and the counterexamples it adds.

    A check point *violates* when its rate is below ``β + beta_margin/2``;
    when any does, the points below ``β + beta_margin`` (the training rate)
    are added, at most ``add_per_round`` in all, split evenly over the check
    sets, each set's worst first (margins rounded to 1e-9, ties by index).

    ``distinct`` holds each check set's :func:`_check_distinct` (they are
    fixed for a training, so it is computed once). ``screen``, the network's
    float32 batch, rates the points first (:func:`_margins`, which counts in
    ``tally``): the answer is the same, in less time.

    Returns
    -------
    tuple
        ``(data, added, violations, checked, worst margin, per-set summary)``.
    """
    found, n_checked, worst, violations, per_set = [], 0, np.inf, 0, []
    distinct = distinct or [None] * len(check_sets)
    for part, known in zip(check_sets, distinct, strict=True):
        if not len(part):
            continue
        margin = _margins(batch, part, known, screen, tally)
        n_checked += margin.size
        worst = min(worst, float(margin.min()))
        v = int(np.sum(margin <= -0.5 * s.beta_margin))
        per_set.append(f"{v}/{margin.size} ({margin.min():+.3f})")
        violations += v
        bad = np.flatnonzero(margin <= 0)
        order = np.lexsort((bad, np.round(margin[bad], 9)))
        found.append(_take(part, bad[order]))
    added = 0
    if violations:
        per = max(1, s.add_per_round // max(1, sum(1 for f in found if len(f))))
        for f in found:
            if len(f):
                more = _take(f, slice(0, per))
                data = data.concat(more)
                added += len(more)
    return data, added, violations, n_checked, worst, per_set


def _proximal_solve(oracle, theta, s: TrainingSettings, iter_cb) -> tuple:
    """Levenberg–Marquardt outer loop of short IPOPT solves of the proximal problem.

    Each step solves ``min ½‖r(θ)‖² + μ/2 ‖θ − θ_k‖²`` with ``inner_iter`` IPOPT
    iterations (Gauss–Newton Hessian); the step is kept when it lowers the
    loss (then ``μ /= 3``), else ``μ *= 4``. Stops when every point has
    ``λ_min(Ω) ≥ ε``, after ``max_iter`` IPOPT iterations in all, or when
    ``μ`` exceeds 1e8.
    """
    P = oracle.P
    x, p = ca.MX.sym("theta", P), ca.MX.sym("p", P + 1)
    loss_cb = _Loss(oracle, P)
    prox = loss_cb(x) + 0.5 * p[P] * ca.sumsqr(x - p[:P])
    keep = (_ProxGradient(oracle, P), _ProxHessian(oracle, P))  # alive while IPOPT runs
    solver = ca.nlpsol("training", "ipopt", {"x": x, "p": p, "f": prox}, ipopt_options(
        tol=1e-14, max_iter=s.inner_iter, extra={"acceptable_iter": 0, **_DEFINITE_MUMPS},
        grad_f=keep[0],
        hess_lag=keep[1], eval_errors_fatal=True, error_on_fail=False))
    loss = oracle.loss(theta)
    mu, iterations, steps, status = s.damping, 0, 0, "Solve_Succeeded"
    while iterations < s.max_iter and not oracle.done(theta):
        sol = solver(x0=theta, p=np.append(theta, mu))
        if oracle.interrupted:
            break
        st = SolverStats.from_casadi(solver.stats())
        iterations += max(1, st.iterations)
        status = st.status
        steps += 1
        trial = np.array(sol["x"]).ravel()
        trial_loss = oracle.loss(trial) if np.all(np.isfinite(trial)) else np.inf
        if trial_loss < loss:
            theta, loss, mu = trial, trial_loss, max(mu / 3.0, 1e-9)
            iter_cb.monitor(loss, oracle.satisfied(theta))
        else:
            mu *= 4.0
            if mu > 1e8:
                break
    if iterations >= s.max_iter and not oracle.done(theta):
        status = "Maximum_Iterations_Exceeded"
    del keep
    return theta, iterations, status, f"{steps} proximal steps"


def _state(theta, data, round_index, dropped, rounds, s, converged, interrupted=False,
           seconds=0.0) -> dict:
    """The whole training state as a dict of plain NumPy arrays."""
    state = {"format": np.array(STATE_FORMAT), "weights": np.array(theta, dtype=float),
             "round": np.array(int(round_index)), "seed": np.array(int(s.seed)),
             "rng_seed_sequence": np.array([int(s.seed)]), "mu": np.array(float(s.damping)),
             "dropped": np.array(int(dropped)), "converged": np.array(int(converged)),
             "interrupted": np.array(int(interrupted)), "seconds": np.array(float(seconds))}
    for f in TrainingData.FIELDS:
        state["data_" + f] = np.array(getattr(data, f))
    for f in fields(RoundLog):
        values = [getattr(r, f.name) for r in rounds]
        state["log_" + f.name] = (np.array(values, dtype=str) if f.type in ("str", str)
                                  else np.array(values, dtype=float))
    return state


def _from_state(state: dict, model: Model) -> tuple:
    """``(theta, data, next round, dropped, rounds)`` from a state dict."""
    if int(np.asarray(state["format"])) != STATE_FORMAT:
        raise ValueError(f"training state of format {int(state['format'])}, "
                         f"expected {STATE_FORMAT}")
    data = TrainingData(*[np.array(state["data_" + f], dtype=float)
                          for f in TrainingData.FIELDS])
    rounds = []
    n_rounds = np.atleast_1d(np.asarray(state["log_round"])).size
    # a field added to RoundLog since the state was saved reads as 0
    logs = {f.name: np.atleast_1d(np.asarray(state.get("log_" + f.name, np.zeros(n_rounds))))
            for f in fields(RoundLog)}
    for i in range(len(logs["round"])):
        kw = {}
        for f in fields(RoundLog):
            v = logs[f.name][i]
            kw[f.name] = (str(v) if f.type in ("str", str) else
                          int(v) if f.type in ("int", int) else float(v))
        rounds.append(RoundLog(**kw))
    return (np.array(state["weights"], dtype=float), data, int(np.asarray(state["round"])),
            int(np.asarray(state["dropped"])), rounds)


def _positional_arity(fn) -> int:
    """Number of required positional parameters of a callable (2 for old checkpoints)."""
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return 1
    kinds = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
    return sum(1 for p in sig.parameters.values()
               if p.kind in kinds and p.default is inspect.Parameter.empty)


def _external_points(model: Model, rows, s: TrainingSettings) -> TrainingData:
    """Training points from rows ``(x, u, r_plant, r_metric[, rate])`` of a callable.

    Without the last column a row is required to contract at ``β`` (``r_metric
    == r_plant``) or ``β_ℓ`` (otherwise), plus ``beta_margin``; with it, at the
    rate it gives.
    """
    n, m, l = model.n, model.m, model.l
    rows = np.asarray(rows, dtype=float)
    if rows.size == 0:
        return _empty_data(model)
    rows = np.atleast_2d(rows)
    width = n + m + 2 * l
    if rows.shape[1] not in (width, width + 1):
        raise ValueError(f"counterexamples must have {width} columns (x, u, r_plant, "
                         f"r_metric) or {width + 1} (and a rate), got {rows.shape[1]}")
    X, U = rows[:, :n], rows[:, n:n + m]
    Rp, Rm = rows[:, n + m:n + m + l], rows[:, n + m + l:width]
    if rows.shape[1] == width + 1:
        beta = rows[:, width]
        if not np.all(np.isfinite(beta) & (beta < 1)):
            raise ValueError("a counterexample's rate must be a finite number below 1")
    else:
        nominal = np.all(Rm == Rp, axis=1)
        relaxed = s.beta if s.beta_relaxed is None else s.beta_relaxed
        beta = np.where(nominal, s.beta, relaxed) + s.beta_margin
    return points_data(model, X, U, Rp, Rm, beta)[0]



def _solve_round(oracle, theta, s: TrainingSettings, monitor) -> tuple:
    """One round's IPOPT solve from ``theta``.

    Returns
    -------
    tuple
        ``(theta, trial, iterations, status, calls)``: ``theta`` is the
        proximal loop's result (``hessian="proximal"``) or the start,
        ``trial`` the candidate (the oracle's best point when IPOPT ended
        worse than it), the IPOPT iterations, the status and a text of the
        callback counts.
    """
    P = oracle.P
    x = ca.MX.sym("theta", P)
    loss_cb = _Loss(oracle, P)
    grad_cb = _Gradient(oracle, P)
    iter_cb = _Iteration(oracle, P, monitor)
    if s.hessian == "proximal":
        theta, iterations, status, calls = _proximal_solve(oracle, theta, s, iter_cb)
        trial = theta
    else:
        extra = {"acceptable_iter": 0}
        casadi = {"grad_f": grad_cb, "iteration_callback": iter_cb, "eval_errors_fatal": True,
                  "error_on_fail": False}
        if s.hessian == "limited-memory":
            extra["hessian_approximation"] = "limited-memory"
        else:
            casadi["hess_lag"] = _Hessian(oracle, P, s.damping)
            extra.update(_DEFINITE_MUMPS)
        solver = ca.nlpsol("training", "ipopt", {"x": x, "f": loss_cb(x)},
                           ipopt_options(tol=1e-12, max_iter=s.max_iter, extra=extra, **casadi))
        sol = solver(x0=theta)
        raw = solver.stats()
        stats = SolverStats.from_casadi(raw)
        iterations = stats.iterations
        calls = (f"f {raw.get('n_call_nlp_f', 0)}, grad {raw.get('n_call_nlp_grad_f', 0)}, "
                 f"hess {raw.get('n_call_nlp_hess_l', 0)}")
        status = "Stalled" if iter_cb.stalled else stats.status
        trial = np.array(sol["x"]).ravel()
    if oracle.best is not None and not (
            np.all(np.isfinite(trial)) and oracle.loss(trial) <= oracle.best[0]):
        trial = oracle.best[1]  # e.g. after IPOPT's L-BFGS diverged
    return theta, trial, iterations, status, calls


class _Trainer:
    """The state of one :func:`train` call and its rounds (Algorithm 1)."""

    def __init__(self, model, network, s, progress, checkpoint, counterexamples,
                 verifier=None):
        self.model, self.network, self.s = model, network, s
        self.say = progress or (lambda line: None)
        self.checkpoint, self.counterexamples = checkpoint, counterexamples
        self.verifier = verifier
        self.old_style = checkpoint is not None and _positional_arity(checkpoint) >= 2
        self.t_start = time.perf_counter()
        self.interrupt_saved = False
        self.flag = None

    def start(self, initial_weights, initial_state):
        """Weights, training points and round logs: fresh or from a saved state."""
        s, model = self.s, self.model
        if initial_state is not None:
            self.theta, self.data, self.k, self.dropped, self.rounds = _from_state(
                initial_state, model)
            self.t_start -= float(np.asarray(initial_state.get("seconds", 0.0)))
        else:
            self.theta = (self.network.initial_weights(s.seed) if initial_weights is None
                          else np.asarray(initial_weights, dtype=float).copy())
            data, self.dropped = grid_data(model, s)
            if s.face_points:
                data = data.concat(face_data(model, data.x, data.r_plant, data.r_metric,
                                             data.beta))
            self.data, self.k, self.rounds = data, 0, []
        P = self.network.n_weights
        if self.theta.shape != (P,):
            raise ValueError(f"weights of shape {self.theta.shape}, the network has {P}")
        self.check_sets = _check_sets(model, s)
        self.check_distinct = _check_distinct(self.check_sets)
        self.converged = bool(self.rounds) and bool(
            initial_state is not None and int(np.asarray(initial_state.get("converged", 0))))

    def save(self, k_next, converged, interrupted=False):
        """Hand the whole state to the checkpoint callable (if any)."""
        if self.checkpoint is None:
            return
        if self.old_style:
            self.checkpoint(np.array(self.theta), self.rounds)
            return
        self.checkpoint(_state(self.theta, self.data, k_next, self.dropped, self.rounds,
                               self.s, converged, interrupted,
                               time.perf_counter() - self.t_start))

    def run(self):
        """Rounds until the check is clean or the budget ends; checkpoint on Ctrl-C."""
        self.flag = _InterruptFlag().__enter__()
        try:
            while not self.converged and self.k < self.s.rounds:
                self.round()
                if self.flag.set:
                    raise self.flag.interrupt()
        except KeyboardInterrupt:
            if not self.interrupt_saved:
                self.interrupt_saved = True
                self.save(self.k, False, interrupted=True)
            raise
        finally:
            self.flag.__exit__(None, None, None)
        if not self.converged:
            s = self.s
            self.say(f"warning: the budget of {s.rounds} rounds ended before the design rate "
                     f"β = {s.beta} (+{s.beta_margin} margin) was met on the training and "
                     "check points")

    def _monitor(self, k):
        ticker = {"last": time.perf_counter(), "iter": 0}

        def monitor(f, sat):
            ticker["iter"] += 1
            now = time.perf_counter()
            if now - ticker["last"] >= 2.0:
                ticker["last"] = now
                self.say(f"  round {k + 1} iter {ticker['iter']:4d}  loss {f:.3e}  "
                         f"satisfied {100 * sat.mean():6.2f}%  ({now - self.t_start:.0f} s)")

        return monitor

    def _solve(self, oracle) -> tuple:
        """Solve of this round, the interrupt handled: ``(iterations, status, calls)``."""
        if oracle.done(self.theta):
            return 0, "Satisfied", ""
        self.theta, trial, iterations, status, calls = _solve_round(
            oracle, self.theta, self.s, self._monitor(self.k))
        if oracle.interrupted:
            if np.all(np.isfinite(trial)):
                self.theta = trial
            self.interrupt_saved = True
            self.save(self.k, False, interrupted=True)
            raise self.flag.interrupt()
        if np.all(np.isfinite(trial)) and oracle.loss(trial) <= oracle.loss(self.theta):
            self.theta = trial
        return iterations, status, calls

    def round(self):
        """One round: solve, check, add counterexamples, log and checkpoint."""
        s, k = self.s, self.k
        t_round = time.perf_counter()
        oracle = _BatchLoss(self.network, self.data, s.epsilon, self.flag,
                            s.diagonal_floor, s.diagonal_weight, s.weight_decay or 0.0)
        oracle_data = self.data
        t_solve = time.perf_counter()
        iterations, status, calls = self._solve(oracle)
        solve_s = time.perf_counter() - t_solve
        loss = oracle.loss(self.theta)
        sat = oracle.satisfied(self.theta)
        frac = float(sat.mean()) if sat.size else 1.0
        if not sat.all():
            self.say(f"  round {k + 1} solve ended ({status}, {iterations} iterations) with "
                     f"{int((~sat).sum())} of {sat.size} training points below the margin ε")
        # counterexample search on points training never saw
        batch = self.network.batch(self.theta)
        tally = _ScreenTally()
        screen = None if s.screen_check is False else self.network.batch(self.theta, np.float32)
        self.data, added, violations, n_checked, worst, per_set = _refine(
            batch, self.check_sets, self.data, s, self.check_distinct, screen, tally)
        external = self._add_from(self.counterexamples, k)
        # training points count like check points: rate above β + beta_margin/2
        slack = _rates(batch, oracle_data) - oracle_data.beta
        train_bad = int(np.sum(slack <= -0.5 * s.beta_margin))
        self.converged = violations == 0 and external == 0 and train_bad == 0
        # the verifier is dear (branch and bound): asked only of a pair that passes all else,
        # and a Ctrl-C stops it at once (the checkpoint then holds this round's start)
        proved_short = 0
        if self.converged and self.verifier is not None:
            with self.flag.raising():
                proved_short = self._add_from(self.verifier, k)
        self.converged = self.converged and proved_short == 0
        log = RoundLog(round=k + 1, points=oracle.N, iterations=iterations,
                       seconds=time.perf_counter() - t_round, loss=loss,
                       fraction_satisfied=frac, status=status, check_points=n_checked,
                       violations=violations, worst_check_rate=worst, added=added,
                       solve_seconds=solve_s, evaluation_seconds=oracle.seconds,
                       product_seconds=oracle.product_seconds,
                       external_added=external, verifier_added=proved_short,
                       rated_again=tally.rated_again, screen_fallbacks=tally.fallbacks)
        self.rounds.append(log)
        self.k = k + 1
        self.say(f"round {self.k}: {log.points} points, {log.iterations} iterations, loss "
                 f"{loss:.2e}, {100 * frac:.2f}% satisfied, check {violations}/{n_checked} "
                 f"violations (worst margin {worst:+.4f}), {external} external points"
                 + (f", {proved_short} verifier points" if proved_short else "")
                 + (f", the float32 screen disagreed with float64 on {tally.fallbacks} "
                    "check set(s), rated in float64 throughout" if tally.fallbacks else "")
                 + f", {log.seconds:.1f} s (solve {solve_s:.1f} s, {calls}) [{log.status}]; "
                 f"by check set: {', '.join(per_set)}")
        self.save(self.k, self.converged)

    def _add_from(self, source, k) -> int:
        """Add the points of a counterexample callable (none: 0); how many were added."""
        if source is None:
            return 0
        more = _external_points(self.model, source(np.array(self.theta), k + 1), self.s)
        self.data = self.data.concat(more)
        return len(more)

    def result(self) -> "TrainingResult":
        """The :class:`TrainingResult` of the rounds run."""
        s = self.s
        final = _state(self.theta, self.data, self.k, self.dropped, self.rounds, s,
                       self.converged, seconds=time.perf_counter() - self.t_start)
        return TrainingResult(weights=self.theta, rounds=self.rounds,
                              seconds=time.perf_counter() - self.t_start,
                              points=self.rounds[-1].points if self.rounds else len(self.data),
                              dropped=self.dropped, converged=self.converged,
                              settings=asdict(s), state=final)


def train(model: Model, network: MetricNetwork, settings: TrainingSettings,
          initial_weights=None, progress: Callable[[str], None] | None = None,
          checkpoint: Callable | None = None, counterexamples: Callable | None = None,
          initial_state: dict | None = None, verifier: Callable | None = None
          ) -> TrainingResult:
    """Learn ``(M, K)`` by IPOPT with counterexample-guided refinement.

    Parameters
    ----------
    model : Model
        The plant.
    network : MetricNetwork
        Architecture of the metric network.
    settings : TrainingSettings
        Rates, grid, budget and seed (``None`` sizes are derived from the model).
    initial_weights : array_like, optional
        Start from these weights instead of a seeded initialisation (the
        training set is rebuilt from the settings).
    progress : callable, optional
        Called with a line of text about every two seconds and after each
        round (iteration, loss, fraction of training points satisfied), and
        with a line starting ``warning:`` when a budget ends before the design
        rate is met on the training or check points.
    checkpoint : callable, optional
        Called after every round (and once more when interrupted) with the whole
        state: ``checkpoint(state)``, ``state`` a dict of plain NumPy arrays
        (weights, every training-point array ``data_*``, the next ``round``,
        ``seed``, ``rng_seed_sequence``, ``mu``, ``dropped``, the round logs
        ``log_*``, ``converged``, ``interrupted``). A callable with two required
        positional parameters is called the old way, ``checkpoint(weights,
        rounds)``.
    counterexamples : callable, optional
        ``counterexamples(weights, round) -> ndarray`` of shape ``(k, n+m+2l)``,
        called after each round's solve; rows ``(x, u, r_plant, r_metric)``
        are added to the training set (rows with ``r_metric == r_plant`` at
        ``β``, the others at ``β_ℓ``, both plus ``beta_margin``; a row with one
        more column is required to contract at the rate that column gives).
        Training stops only when it returns an empty array and the check passes.
    initial_state : dict, optional
        A state given to ``checkpoint``; training continues from it and gives
        the same weights, bit for bit, as the uninterrupted run.
    verifier : callable, optional
        Like ``counterexamples``, but called only after a round that has
        converged on everything else (check, training points and
        ``counterexamples``): its rows are the points where the design rate is
        not yet proved (e.g.
        :class:`ccm_casadi.continuous_certificate.VerifierCounterexamples`).
        Training stops when it returns an empty array.

    Returns
    -------
    TrainingResult

    Raises
    ------
    KeyboardInterrupt
        After a Ctrl-C, once the checkpoint of the current state is written.
    """
    s = settings.resolved(model)
    # one BLAS thread, NumPy's and CasADi's (IPOPT's MUMPS): a product's summation order,
    # hence its last bits, depends on the thread count, and the counterexample searches
    # amplify 1e-10 into another pair (measured: 21 vs 22 counterexamples in round 1,
    # weights 0.13 apart); one thread gives the same pair on every machine, in this
    # process or on a Dask worker
    with one_blas_thread():
        run = _Trainer(model, network, s, progress, checkpoint, counterexamples, verifier)
        run.start(initial_weights, initial_state)
        run.run()
        return run.result()
