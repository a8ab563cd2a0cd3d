"""A verified lower bound on the contraction rate over the continuous domain.

The pair ``(M, K)`` contracts the plant at rate ``β`` at a point when

    Ω = (1 − β) M(x, r̂) − Φᵀ M(x+, r̂) Φ ≻ 0,   Φ = A(x, u, r) + B(x, u, r) K(x, r̂),

i.e. when ``β < ρ(z) = 1 − λ_max(Φᵀ M(x+) Φ, M(x))`` (a generalised
eigenvalue). The *nominal* domain is ``z = (x, u, r) ∈ X × U × R`` with
``r̂ = r`` and ``x+ = f(r, x) + g(r, x) u ∈ X``; the *robust* domain of
Proposition 1 adds ``r̂ ∈ R`` independent of ``r``. :func:`verify` returns
``β_verified ≤ min ρ`` over the whole continuous domain, the smallest rate
seen at a concrete point (an upper bound on the minimum), and the gap.

Why the bound is sound, step by step
------------------------------------
1. **Boxes.** Branch and bound keeps a list of boxes whose union holds every
   point of the domain; splitting a box into two halves keeps the union, and
   so does shrinking a box to a smaller one that holds all its domain points
   (step 3). The verified rate is the smallest lower bound over the boxes that
   are left, so it is a lower bound of ``ρ`` at every point of the domain. A
   half lies inside its box, so it keeps the larger of its own bound and its
   box's.
2. **Affine forms.** In a box each coordinate becomes an affine form on its
   own noise symbol (:mod:`ccm_casadi.affine`). The plant's successor and
   exact Jacobians ``(x+, A, B)`` and the metric's ``(M, K)`` are evaluated by
   walking their CasADi graphs (:mod:`ccm_casadi.graph`) with rigorous
   affine operations, so each computed form contains the true value at every
   point of the box, rounding included.
3. **The face x+ ∈ ∂X.** A box whose successor's hull crosses a face is
   first shrunk (:func:`_contract`): from the affine form of each ``x+_i``
   over the box, a domain point's coordinate ``z_j`` must satisfy
   ``X̲_i ≤ c + G_j ε_j ± R_j ≤ X̄_i`` (``R_j`` the rest of the form's radius),
   which bounds ``ε_j`` and so ``z_j``; the bounds are rounded outward, so no
   domain point is lost, and a side left empty means the box holds none (it is
   discharged). The plant is evaluated again on the shrunk box, up to three
   times while it keeps shrinking. If the interval hull of ``x+`` misses ``X``
   the box holds no point of the domain and is discharged. If it lies inside ``X``
   the form of ``x+`` is used as it is (keeping its correlation with ``x``,
   ``u``, ``r``). Otherwise the box is cut by the face, and it gets the larger
   of two bounds, each sound for its domain points (the second is tried only
   where every coordinate of ``x+`` keeps at least :data:`_WHOLE_WORTH` of
   its hull inside ``X``, a choice of cost: a maximum of fewer sound bounds
   is still sound): (a) every coordinate of
   ``x+`` whose hull crosses a face is replaced by an independent form
   covering ``hull(x+_i) ∩ X_i`` on a noise symbol of its own (the others keep
   their forms); every domain point of the box has its successor in that set;
   (b) the forms are kept as they are, which bounds the rate at *all* points
   of the box, with the metric evaluated at successors outside ``X`` too (a
   superset of the domain points).
4. **Positive definite metrics.** A symmetric matrix is positive definite
   when all pivots of its LDLᵀ factorisation are positive. The factorisation
   is carried out in affine arithmetic on the whole family of ``M(x)`` over
   the box, and on that of ``M(x+)`` (their symmetric parts ``(M + Mᵀ)/2``,
   the part a quadratic form sees), after a congruence ``P M_c Pᵀ ≈ I``
   (any invertible ``P`` keeps definiteness, so ``P`` is an ordinary float
   computation). Only when every pivot's lower bound is positive is a rate
   claimed for the box. The learned metric ``M = m I + L Lᵀ`` with ``m > 0``
   is positive definite at every point by construction, so for it these two
   proofs are not needed.
5. **From matrices to a rate.** With affine forms of ``S = Φᵀ M(x+) Φ`` and
   ``M = M(x)`` and any invertible ``P`` (from the centres: ``P M_c Pᵀ ≈ I``
   and ``P S_c Pᵀ`` nearly diagonal), ``λ_max(S, M) = λ_max(PSPᵀ, PMPᵀ)``.
   The products are formed in that frame (``Ψ = Φ Pᵀ`` by scaled forms, then
   ``P S Pᵀ = Ψᵀ M(x+) Ψ``), so their remainders are not magnified by ``P``
   afterwards, and as ``(RΨ)ᵀ(RΨ) + Ψᵀ(M(x+) − RᵀR)Ψ`` with ``RᵀR`` the
   centre of ``M(x+)`` and the residual enclosed rigorously
   (:func:`_sandwich`). The metrics enter by their symmetric parts (all that
   ``δᵀ Ω δ`` sees), so ``(PSPᵀ)_ij`` and ``(PSPᵀ)_ji`` enclose the same
   exact value and the narrower of the two forms serves both.
   For ``M ≻ 0`` (step 4), ``λ_max(S, M) < t`` exactly when
   ``t M − S ≻ 0``, and that is proved, as in step 4, by an LDLᵀ in affine
   arithmetic of ``t PMPᵀ − PSPᵀ`` whose entries carry every rounding error
   (the congruences by Higham's ``γ_k``, :func:`ccm_casadi.interval.gamma`;
   the centre and coefficients of ``t N − C`` by ``4u`` of their
   magnitudes). For ``n = 2`` the same proof takes a closed form instead
   of the factorisation (:func:`_pair_positive`: ``a ≥ a̲ > 0`` and
   ``c̲ > b̄²/a̲`` for the entries' bounds prove every member ``[[a, b],
   [b, c]]`` positive definite, as its Schur complement ``c − b²/a ≥
   c̲ − b̄²/a̲``), at a fraction of the cost and never looser on the
   verifier's near-diagonal families. The smallest such ``t`` is found by
   bisection (16 steps), started from a Gershgorin/Weyl bound (plus a
   relative margin of 10⁻⁹) or, where that is not finite, from a bracket
   above the centre's eigenvalue. Where the test does not confirm that top
   (it loses at second order, so a true top can fail and a larger one pass),
   up to three wider tops are tried (:func:`_confirmed_top`); any ``t`` the
   test confirms is a bound, so the choice of tries is one of cost. The largest
   eigenvalue's direction comes last in the factorisation, so the spread of
   the off-diagonal entries enters its pivot only at second order. The box's
   bound is ``1 − t`` (rounded down). For the learned metric the families
   are Loewner-order bounds instead of enclosures
   (:meth:`ccm_casadi.network_bounds.NetworkProgram._loewner`):
   ``M_low ⪯ M(x)`` and ``M(x+) ⪯ M_up`` at every point, so
   ``S ⪯ Φᵀ M_up Φ`` (congruence keeps the order) and, as ``t ≥ 0``,
   ``t M(x) − S ⪰ t M_low − Φᵀ M_up Φ``: proving the right-hand side
   positive definite proves the left. ``M_up`` bounds the quadratic
   remainder ``ΔL ΔLᵀ`` by a diagonal matrix (any positive weights give a
   sound one, :func:`ccm_casadi.network_bounds._weighted_diagonal_bound`),
   shaped per box by float weights from the centre's ``Ψ = Φ Pᵀ``
   (:func:`_remainder_costs`) so that little of it lands where the pencil is
   most sensitive. ``M_low`` is the tangent of the matrix
   convex ``L ↦ L Lᵀ`` at ``θ L_c``, with ``θ = 1`` first and smaller ``θ``
   (down to ``M ⪰ m I``) where that proves nothing or proves only with a
   widened top; the largest of these sound bounds is kept.
6. **Not proved is never proved.** A NaN or infinite value anywhere, a
   metric that is not proved positive definite on the box, or a bracket top
   that LDLᵀ confirms neither as it is nor widened gives the box the bound
   ``−inf``; it can only be split, never counted as proved. Libm's ``exp``,
   ``tanh``, ``log`` are assumed accurate to 16 ulps
   (:data:`ccm_casadi.interval.TRANSCENDENTAL_ULPS`), a stated margin well
   above their documented error.

Search
------
The box with the smallest bound is split first (best first), along the
coordinate whose noise symbol contributes most to the bound's radius. At the
centre of every evaluated box whose successor lies in ``X`` the rate is
computed in floating point (independently, with CasADi's compiled
Functions); the smallest is the *sampled* worst rate, an upper bound of the
minimum. The search stops when every box's bound is within ``tol`` of that
upper bound, when every box proves ``target`` (if given), when a concrete
point falls below ``target`` (the target cannot be proved), or when the box
budget is spent.

Scale-out
---------
Boxes are evaluated in chunks of a fixed size (the last one padded), so a
box's bound never depends on which worker evaluated it or on its neighbours;
the chunks are independent tasks on a Dask cluster
(:func:`ccm_casadi.engine.dask_client`). The result does not depend on the
number of workers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .affine import Affine
from .engine import map_chunks, share
from .graph import GraphProgram
from .interval import Interval, gamma, lower_text, round_down, round_up, up_sum
from .model import Model
from .rates import point_rates

_U_ = np.finfo(float).eps / 2
_TINY_ = np.finfo(float).smallest_subnormal

# Part of every cached verification's key, and of a pair's design key when training asks
# the verifier (run.design_key): bump it whenever a change here (or in the arithmetic it
# uses) can change a bound, so no report reuses an older verdict or pair.
VERIFIER_VERSION = 13

__all__ = ["VERIFIER_VERSION", "RateProblem", "box_bounds", "VerificationResult", "verify",
           "rate_problem"]


@dataclass
class RateProblem:
    """What the verifier bounds: a plant, a metric and the domain (plain, picklable data).

    Parameters
    ----------
    plant : GraphProgram
        ``(x, u, r) -> (x+, A, B)``.
    metric : GraphProgram or NetworkProgram
        ``(x, r̂) -> (M, K)``.
    state_box, input_box, parameter_box : ndarray
        The boxes ``X``, ``U`` and ``R``.
    robust : bool
        Robust domain (``r̂`` independent of ``r``) instead of nominal.
    plant_serialized, metric_serialized : str
        The same Functions serialised, for the floating-point rates at box centres.
    _functions : dict
        Cache of the deserialised Functions (not sent to workers).
    """

    plant: GraphProgram
    metric: object
    state_box: np.ndarray
    input_box: np.ndarray
    parameter_box: np.ndarray
    robust: bool = False
    plant_serialized: str = ""
    metric_serialized: str = ""
    _functions: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n(self) -> int:
        """Number of states."""
        return self.state_box.shape[0]

    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.input_box.shape[0]

    @property
    def l(self) -> int:  # noqa: E743 - the paper's symbol
        """Number of parameters."""
        return self.parameter_box.shape[0]

    @property
    def domain_box(self) -> np.ndarray:
        """The box of ``z = (x, u, r[, r̂])`` searched, shape (d, 2)."""
        parts = [self.state_box, self.input_box, self.parameter_box]
        if self.robust:
            parts.append(self.parameter_box)
        return np.vstack(parts)

    def function(self, which: str) -> ca.Function:
        """The deserialised CasADi Function ``"plant"`` or ``"metric"`` (cached).

        Parameters
        ----------
        which : {"plant", "metric"}
            Which Function.

        Returns
        -------
        casadi.Function
        """
        if which not in self._functions:
            text = self.plant_serialized if which == "plant" else self.metric_serialized
            self._functions[which] = ca.Function.deserialize(text)
        return self._functions[which]

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_functions"] = {}
        return state


def rate_problem(model: Model, metric: ca.Function, robust: bool = False, network=None,
                 weights=None) -> RateProblem:
    """The verification problem of a plant and a metric Function ``(x, r) -> (M, K)``.

    Parameters
    ----------
    model : Model
        The plant.
    metric : casadi.Function
        The metric and gain (the trained pair's ``metric.casadi`` or a common metric).
    robust : bool
        Bound the robust rate of Proposition 1 instead of the nominal one.
    network : MetricNetwork, optional
        When ``metric`` is this network with ``weights``, its layers are bounded
        directly (:mod:`ccm_casadi.network_bounds`, same bounds, faster).
    weights : array_like, optional
        The network's flat weights.

    Returns
    -------
    RateProblem
    """
    from .network_bounds import NetworkProgram

    if not metric.is_a("SXFunction"):
        metric = metric.expand()
    lin = model.linearisation
    program = (NetworkProgram.from_network(network, weights) if network is not None
               else GraphProgram.from_function(metric))
    return RateProblem(GraphProgram.from_function(lin), program,
                       model.state_box.copy(), model.input_box.copy(),
                       model.parameter_box.copy(), bool(robust), lin.serialize(),
                       metric.serialize())


# ---------------------------------------------------------------- matrices of forms
def _matmul(A, B):
    """Product of two matrices given as nested lists of scalar forms (or 0.0)."""
    rows, inner, cols = len(A), len(B), len(B[0])
    out = []
    for i in range(rows):
        row = []
        for j in range(cols):
            acc = 0.0
            for k in range(inner):
                a, b = A[i][k], B[k][j]
                if isinstance(a, float) and a == 0.0 or isinstance(b, float) and b == 0.0:
                    continue
                term = a * b if not isinstance(a, float) else b * a
                acc = term if isinstance(acc, float) and acc == 0.0 else acc + term
            row.append(acc)
        out.append(row)
    return out


def _add(A, B):
    return [[b if isinstance(a, float) and a == 0.0 else (a if isinstance(b, float) and b == 0.0
             else a + b) for a, b in zip(ra, rb, strict=True)] for ra, rb in zip(A, B, strict=True)]


def _transpose(A):
    return [list(col) for col in zip(*A, strict=True)]


def _as_matrix(entries, shape, N: int, k: int):
    """Column-major entries of a graph output -> nested list of forms (rows of columns).

    Constant entries (floats, or intervals from constant folding) become forms
    without noise symbols, so every later product is rounded rigorously.
    """
    r, c = shape
    return [[_as_form(entries[i + j * r], N, k) for j in range(c)] for i in range(r)]


def _as_form(v, N: int, k: int):
    if isinstance(v, Affine):
        return v
    if isinstance(v, float) and v == 0.0:
        return 0.0
    iv = v if isinstance(v, Interval) else Interval.point(np.float64(v))
    iv = Interval(np.broadcast_to(iv.lo, (N,)).copy(), np.broadcast_to(iv.hi, (N,)).copy())
    return Affine.from_interval(iv, k)


def _stack(A, N, k):
    """Nested list of forms -> arrays ``c (N, r, c)``, ``G (N, r, c, k)``, ``e (N, r, c)``."""
    r, cols = len(A), len(A[0])
    C, G, E = np.zeros((N, r, cols)), np.zeros((N, r, cols, k)), np.zeros((N, r, cols))
    for i in range(r):
        for j in range(cols):
            a = A[i][j]
            if isinstance(a, Affine):
                C[:, i, j], G[:, i, j], E[:, i, j] = a.c, a.G, a.e
    return C, G, E


# ---------------------------------------------------------------- the bound of a box
def _slots(problem: RateProblem):
    """Noise symbols: x, u, r, [r̂], the lifted successor, then the network outputs' errors.

    Returns ``(d, z_slots, y_slots, fresh_at_x, fresh_at_successor, k)``.
    """
    n, m, l = problem.n, problem.m, problem.l
    d = n + m + l + (l if problem.robust else 0)
    outputs = getattr(problem.metric, "n_outputs", 0)
    f0 = d + n
    fresh_x = list(range(f0, f0 + outputs)) if outputs else None
    fresh_y = list(range(f0 + outputs, f0 + 2 * outputs)) if outputs else None
    return d, list(range(d)), list(range(d, d + n)), fresh_x, fresh_y, f0 + 2 * outputs


def _successor(problem, xn, N, k, y_slots, lift: bool = True):
    """Forms of ``x+`` for the bound, and the masks of discharged and cut boxes.

    With ``lift``, each coordinate whose hull crosses a face of ``X`` is
    replaced by an independent form on ``hull ∩ X`` (its own noise symbol);
    the coordinates inside ``X`` keep their correlated forms. Without it every
    form is kept as it is, covering the successors of all points of the box.
    """
    X = problem.state_box
    hull_lo, hull_hi = _hull(xn)
    bad = ~(np.all(np.isfinite(hull_lo), axis=1) & np.all(np.isfinite(hull_hi), axis=1))
    empty = np.any((hull_hi < X[:, 0]) | (hull_lo > X[:, 1]), axis=1) & ~bad
    crossing = ~((hull_lo >= X[:, 0]) & (hull_hi <= X[:, 1])) & ~empty[:, None]
    cut = np.any(crossing, axis=1)
    if not lift or not np.any(cut):
        return xn, empty, cut, bad
    lo = np.clip(hull_lo, X[:, 0], X[:, 1])
    hi = np.clip(hull_hi, X[:, 0], X[:, 1])
    hi = np.maximum(hi, lo)
    lifted = Affine.from_box(lo, hi, y_slots, k)
    out = []
    for j, (v, w) in enumerate(zip(xn, lifted, strict=True)):
        c = crossing[:, j]
        out.append(Affine(np.where(c, w.c, v.c), np.where(c[:, None], w.G, v.G),
                          np.where(c, w.e, v.e)))
    return out, empty, cut, bad


def _hull(xn) -> tuple:
    """The interval hulls ``(lo, hi)`` of the successor's forms, shape (N, n) each."""
    hulls = [v.interval() for v in xn]
    return np.stack([iv.lo for iv in hulls], axis=1), np.stack([iv.hi for iv in hulls], axis=1)


def _contract(problem, xn, lo, hi):
    """Shrink boxes to the points whose successor can lie in ``X`` (an affine contractor).

    For a domain point of a box, each ``x+_i = c + Σ_s G_s ε_s + e η`` lies in
    ``[X̲_i, X̄_i]``, so for a coordinate ``j`` (symbol ``ε_j``, ``z_j = mid_j +
    rad_j ε_j``) ``G_j ε_j ∈ [X̲_i − c − R_j, X̄_i − c + R_j]``, where ``R_j``
    bounds the rest of the form (the total radius less ``|G_j|``). Every bound
    is rounded outward, so the returned box holds every domain point of the
    given one. Returns ``(lo, hi, none)``; ``none`` marks boxes left with no
    domain point (some side became empty).
    """
    X = problem.state_box
    mid, rad = Interval(lo, hi).mid_rad()
    elo, ehi = -np.ones_like(lo), np.ones_like(hi)
    d = lo.shape[1]
    for i, v in enumerate(xn):
        if not isinstance(v, Affine):
            continue
        G = v.G[:, :d]
        with np.errstate(all="ignore"):
            rest = round_up(v.radius()[:, None] - np.abs(G))
            a = round_down(round_down(X[i, 0] - v.c)[:, None] - rest)
            b = round_up(round_up(X[i, 1] - v.c)[:, None] + rest)
            qa, qb = a / G, b / G
        ok = (G != 0.0) & np.isfinite(qa) & np.isfinite(qb)
        low = np.where(G > 0, round_down(qa), round_down(qb))
        high = np.where(G > 0, round_up(qb), round_up(qa))
        elo = np.where(ok, np.maximum(elo, low), elo)
        ehi = np.where(ok, np.minimum(ehi, high), ehi)
    with np.errstate(all="ignore"):
        nlo = np.maximum(lo, round_down(mid + round_down(rad * elo)))
        nhi = np.minimum(hi, round_up(mid + round_up(rad * ehi)))
    finite = np.all(np.isfinite(nlo) & np.isfinite(nhi), axis=1)
    none = finite & np.any(nlo > nhi, axis=1)
    keep = (finite & ~none)[:, None]
    return np.where(keep, nlo, lo), np.where(keep, nhi, hi), none


# Passes of the contractor on boxes cut by the face, and the shrink that earns another
_CONTRACT_PASSES = 3
_CONTRACT_WORTH = 0.9


def _contract_boxes(problem, lo, hi):
    """:func:`_contract` on the boxes whose successor's hull crosses a face of ``X``.

    The plant is evaluated again on the boxes that shrank (each pass narrows
    the forms), up to :data:`_CONTRACT_PASSES` times. Returns ``(lo, hi,
    none)``.
    """
    d = lo.shape[1]
    lo, hi = lo.copy(), hi.copy()
    none = np.zeros(lo.shape[0], dtype=bool)
    idx = np.arange(lo.shape[0])
    for _ in range(_CONTRACT_PASSES):
        z = Affine.from_box(lo[idx], hi[idx], list(range(d)), d)
        xn = _plant_forms(problem, z, idx.size, d)[0]
        # boxes whose hull misses X are left as they are: the bound discharges them
        sub = np.flatnonzero(_successor(problem, xn, idx.size, d, [], lift=False)[2])
        if sub.size == 0:
            break
        xs = [Affine(v.c[sub], v.G[sub], v.e[sub]) if isinstance(v, Affine) else v
              for v in xn]
        a, b = lo[idx[sub]], hi[idx[sub]]
        nlo, nhi, gone = _contract(problem, xs, a, b)
        lo[idx[sub]], hi[idx[sub]] = nlo, nhi
        none[idx[sub]] |= gone
        shrunk = ~gone & np.any(nhi - nlo < _CONTRACT_WORTH * (b - a), axis=1)
        idx = idx[sub[shrunk]]
        if idx.size == 0:
            break
    return lo, hi, none


def _congruence(Mc, Sc):
    """A float ``P`` with ``P Mc Pᵀ ≈ I`` and ``P Sc Pᵀ`` nearly diagonal (NaN where Mc ⊁ 0)."""
    n = Mc.shape[-1]
    ok = np.all(np.isfinite(Mc), axis=(1, 2)) & np.all(np.isfinite(Sc), axis=(1, 2))
    Mc = np.where(ok[:, None, None], 0.5 * (Mc + np.swapaxes(Mc, 1, 2)), np.eye(n))
    d, V = np.linalg.eigh(Mc)
    pd = ok & (d[:, 0] > 0)
    d = np.where(pd[:, None], d, 1.0)
    P = np.swapaxes(V, 1, 2) / np.sqrt(d)[:, :, None]
    C = P @ np.where(ok[:, None, None], Sc, 0.0) @ np.swapaxes(P, 1, 2)
    _, Q = np.linalg.eigh(0.5 * (C + np.swapaxes(C, 1, 2)))
    P = np.swapaxes(Q, 1, 2) @ P
    return np.where(pd[:, None, None], P, np.nan)


def _spectral_bound(R):
    """Upper bound of the spectral radius of non-negative matrices ``R`` (row sum, Frobenius)."""
    n = R.shape[-1]
    rows = np.max(np.sum(R, axis=2), axis=1)
    frob = np.sqrt(np.sum(R * R, axis=(1, 2)))
    return round_up(np.minimum(rows, frob) * (1 + gamma(n * n + 2)))


def _gershgorin(C, R, upper: bool):
    """Gershgorin bound of the largest (``upper``) or smallest eigenvalue of every ``C ± R``."""
    n = C.shape[-1]
    off_mask = 1.0 - np.eye(n)
    diag = np.diagonal(C, axis1=1, axis2=2)
    diag_r = np.diagonal(R, axis1=1, axis2=2)
    off = round_up(np.sum(off_mask * (np.abs(C) + R), axis=2) * (1 + gamma(2 * n)))
    if upper:
        return np.max(round_up(round_up(diag + diag_r) + off), axis=1)
    return np.min(round_down(round_down(diag - diag_r) - off), axis=1)


def _eig_bounds(C2, rad, frob, err, upper: bool):
    """λ̄ (``upper``) or λ̲ of every matrix in the affine family; the better of two bounds.

    Weyl: the centre's Gershgorin bound plus a bound of the spread's spectral
    radius. Gershgorin of the whole family: the centre's entries widened by
    the spread.
    """
    zero = np.zeros_like(C2)
    g0 = _gershgorin(C2, zero, upper)
    spread = np.minimum(_spectral_bound(round_up(rad + err)),
                        round_up(frob + _spectral_bound(err)))
    whole = _gershgorin(C2, round_up(rad + err), upper)
    if upper:
        return np.minimum(round_up(g0 + spread), whole)
    return np.maximum(round_down(g0 - spread), whole)


def _transform_forms(P, C, G, E):
    """``P (C + Σ ε_i G_i ± E) Pᵀ`` as an affine matrix ``(C2, G2, E2)``, rounding included."""
    Pt = np.swapaxes(P, 1, 2)
    absP, absPt = np.abs(P), np.abs(Pt)
    B, n, k = G.shape[0], P.shape[-1], G.shape[-1]
    C2 = P @ C @ Pt
    # (P G_i) Pᵀ for all i at once: two batched products of n × n by n × (n k) matrices
    # (the same sums, in the same order, as one product per symbol)
    T = (P @ G.reshape(B, n, n * k)).reshape(B, n, n, k)              # T[a, b] = Σ P[a, c] G[c, b]
    G2 = np.swapaxes((P @ np.swapaxes(T, 1, 2).reshape(B, n, n * k)).reshape(B, n, n, k), 1, 2)
    mags = absP @ (np.abs(C) + np.sum(np.abs(G), axis=-1)) @ absPt
    E2 = round_up((absP @ E @ absPt + gamma(2 * n + 2) * mags) * (1 + 4 * gamma(n)))
    return C2, G2, E2


def _ldl_positive(C, G, E) -> np.ndarray:
    """Whether every matrix of the affine family ``C + Σ ε_i G_i ± E`` is positive definite.

    An LDLᵀ factorisation in affine arithmetic: all pivots positive for every
    member means positive definite. The last pivot (the direction of the
    largest eigenvalue of ``S``) feels the off-diagonal spread only at second
    order, unlike Gershgorin's bound.
    """
    n = C.shape[-1]
    F = [[Affine(C[:, i, j], G[:, i, j], E[:, i, j]) for j in range(n)] for i in range(n)]
    ok = np.ones(C.shape[0], dtype=bool)
    Lmat = [[None] * n for _ in range(n)]
    pivots = []
    for j in range(n):
        d = F[j][j]
        for k in range(j):
            d = d - Lmat[j][k].sq() * pivots[k]
        lo = d.interval().lo
        ok &= np.isfinite(lo) & (lo > 0)
        pivots.append(d)
        for i in range(j + 1, n):
            a = F[i][j]
            for k in range(j):
                a = a - Lmat[i][k] * Lmat[j][k] * pivots[k]
            Lmat[i][j] = a / d
    return ok


def _positivity_test(N2, NG, NE, C2, CG, CE):
    """The test ``t ↦ (t N − C ≻ 0 for every member of both families)`` for these families.

    Two by two families take the closed form of :func:`_pair_positive` (its
    entries extracted once, for all the ``t`` of a bisection), larger ones the
    LDLᵀ in affine arithmetic of :func:`_family_positive`.

    Parameters
    ----------
    N2, NG, NE, C2, CG, CE : ndarray
        Centres, generators and error radii of ``N`` and ``C``.

    Returns
    -------
    callable
        ``t (B,) -> bool (B,)``.
    """
    if N2.shape[-1] == 2:
        pencil = _PairPencil(N2, NG, NE, C2, CG, CE)
        return lambda t: _pair_positive(t, pencil)
    return lambda t: _family_positive(t, N2, NG, NE, C2, CG, CE)


def _family_positive(t, N2, NG, NE, C2, CG, CE):
    """Whether ``t N − C ≻ 0`` for every member of both affine families (per box).

    The centre and coefficients of ``t N − C`` are computed in floating point;
    their rounding (at most two roundings each, ``2u`` of the magnitudes) is
    added to the error radius together with ``|t| E_N + E_C``.
    """
    with np.errstate(all="ignore"):
        ta = np.abs(t)
        centre = t[:, None, None] * N2 - C2
        gens = t[:, None, None, None] * NG - CG
        rounding = 4 * _U_ * (ta[:, None, None] * np.abs(N2) + np.abs(C2) + np.sum(
            ta[:, None, None, None] * np.abs(NG) + np.abs(CG), axis=-1))
        err = round_up((ta[:, None, None] * NE + CE + rounding) * (1 + 4 * _U_) + 1e-300)
        return _ldl_positive(centre, gens, err)


class _PairPencil:
    """The entries of two 2×2 affine families ``N``, ``C`` that :func:`_pair_positive` uses.

    Parameters
    ----------
    N2, NG, NE, C2, CG, CE : ndarray
        Centres ``(B, 2, 2)``, generators ``(B, 2, 2, k)`` and error radii
        ``(B, 2, 2)`` of ``N`` and ``C``.
    """

    _ENTRIES = ((0, 0), (1, 1), (1, 0))

    def __init__(self, N2, NG, NE, C2, CG, CE):
        rows, cols = [i for i, _ in self._ENTRIES], [j for _, j in self._ENTRIES]
        self.nc, self.cc = N2[:, rows, cols], C2[:, rows, cols]          # (B, 3)
        self.ng = np.ascontiguousarray(NG[:, rows, cols])                # (B, 3, k)
        self.cg = np.ascontiguousarray(CG[:, rows, cols])
        self.ne, self.ce = NE[:, rows, cols], CE[:, rows, cols]
        # magnitudes of the terms of every coefficient, for their rounding errors
        self.nmag = np.abs(self.nc) + np.sum(np.abs(self.ng), axis=-1)
        self.cmag = np.abs(self.cc) + np.sum(np.abs(self.cg), axis=-1)


def _pair_positive(t, pencil: _PairPencil) -> np.ndarray:
    """Whether every member of the 2×2 family ``t N − C`` is positive definite (per box).

    Each member ``[[a, b], [b, c]]`` has ``a ≥ a̲``, ``|b| ≤ b̄`` and ``c ≥ c̲``,
    the bounds of the entries' forms (centre ∓ the sum of the generators'
    magnitudes and the error radius; the entry ``(1, 0)`` encloses the
    symmetric value ``b``). A symmetric 2×2 matrix with ``a > 0`` is
    positive definite exactly when its Schur complement ``c − b²/a`` is
    positive, and ``c − b²/a ≥ c̲ − b̄²/a̲`` when ``a ≥ a̲ > 0``: so
    ``a̲ > 0`` and ``c̲ > b̄²/a̲`` prove the family positive definite. The
    congruence makes ``b``'s centre nearly zero, so ``b̄`` is the spread and
    the test loses only at second order, like the LDLᵀ in affine arithmetic,
    at a fraction of its cost. Rounding: the coefficients of ``t N − C``
    carry ``4u`` of their terms' magnitudes (twice the two roundings of each,
    which also covers summing the magnitudes in floating point), the sums of
    magnitudes are rounded up (:func:`ccm_casadi.interval.up_sum`), and every
    further operation is rounded outward; NaN anywhere fails a comparison,
    so it proves nothing.
    """
    with np.errstate(all="ignore"):
        ta = np.abs(t)[:, None]
        centre = t[:, None] * pencil.nc - pencil.cc                               # (B, 3)
        spread = up_sum(np.abs(t[:, None, None] * pencil.ng - pencil.cg), axis=-1)
        rounding = 4 * _U_ * (ta * pencil.nmag + pencil.cmag)
        err = round_up((ta * pencil.ne + pencil.ce + rounding) * (1 + 4 * _U_) + 1e-300)
        radius = round_up(spread + err)
        a_lo = round_down(centre[:, 0] - radius[:, 0])
        c_lo = round_down(centre[:, 1] - radius[:, 1])
        b_up = round_up(np.abs(centre[:, 2]) + radius[:, 2])
        schur = round_up(round_up(b_up * b_up) / a_lo)
        return (a_lo > 0) & (c_lo > schur)


def _positive_definite(Mf, N, k) -> np.ndarray:
    """Whether every member of the affine matrix family ``Mf`` is positive definite.

    Definiteness is that of the quadratic form, so of the symmetric part
    ``(M + Mᵀ)/2``: the LDLᵀ reads the lower triangle only, and a metric
    Function whose output is not symmetric would otherwise be judged by
    ``tril(M) + tril(M, −1)ᵀ`` (found by an audit: ``M = [[1, 2.4 x₂], [0, 1]]``
    passed where its symmetric part is indefinite). A congruence with ``P``
    from the centre (``P M_c Pᵀ ≈ I``, any invertible ``P`` is allowed) keeps
    LDLᵀ well conditioned; NaN anywhere is "not proved".
    """
    Mc, MG, ME = _stack(_symmetric_part(Mf), N, k)
    P = _congruence(Mc, Mc)
    N2, NG, NE = _transform_forms(P, Mc, MG, ME)
    with np.errstate(all="ignore"):
        return _ldl_positive(N2, NG, NE) & np.all(np.isfinite(N2), axis=(1, 2))


def _take(F, idx):
    """The boxes ``idx`` of a nested list of forms (anything else, e.g. a zero, stays)."""
    return [[v[idx] if isinstance(v, Affine) else v for v in row] for row in F]


def _rate_bound(M0, S, M1, N, k, structural: bool = False, steps: int = 16):
    """Lower bound of ``1 − λ_max(S, M0)`` over each box, and each noise symbol's weight.

    With ``M0 ≻ 0`` proved on the box (LDLᵀ of its affine family), ``t`` is a
    proved upper bound of ``λ_max(S, M0)`` when ``t M0 − S ≻ 0`` for every
    member of the affine families (LDLᵀ again); the smallest such ``t`` is
    found by bisection between the centre's largest eigenvalue (below which
    nothing can be proved) and a Gershgorin/Weyl bound, or a bracket from
    above when that is not finite. ``M(x+) ≻ 0`` is proved too, so a rate is
    only claimed where both metrics are positive definite; with ``structural``
    (``M = m I + L Lᵀ``, ``m > 0``) both are positive definite everywhere and
    ``M0`` may be any lower bound of ``M(x)`` in Loewner order: for ``t ≥ 0``,
    ``t M(x) − S ⪰ t M0 − S``. A top the test refuses is widened
    (:func:`_confirmed_top`); the boxes where that was needed are returned too.
    """
    Mc, MG, ME = _stack(M0, N, k)
    Sc, SG, SE = _stack(S, N, k)
    P = _congruence(Mc, Sc)
    C2, CG, CE = _transform_forms(P, Sc, SG, SE)
    N2, NG, NE = _transform_forms(P, Mc, MG, ME)
    crad, nrad = np.sum(np.abs(CG), axis=-1), np.sum(np.abs(NG), axis=-1)
    cfrob = np.sum(np.sqrt(np.sum(CG * CG, axis=(1, 2))), axis=-1)
    nfrob = np.sum(np.sqrt(np.sum(NG * NG, axis=(1, 2))), axis=-1)
    top = _eig_bounds(C2, crad, cfrob, CE, upper=True)
    bottom = _eig_bounds(N2, nrad, nfrob, NE, upper=False)
    with np.errstate(all="ignore"):
        t_hi = np.where(bottom > 0, round_up(np.maximum(top, 0.0) / bottom), np.inf)
        t_lo = np.max(np.diagonal(C2, axis1=1, axis2=2), axis=1) / np.min(
            np.diagonal(N2, axis1=1, axis2=2), axis=1)
    finite = np.isfinite(t_lo) & np.all(np.isfinite(C2), axis=(1, 2)) & np.all(
        np.isfinite(N2), axis=(1, 2))
    t_lo = np.where(finite, np.maximum(t_lo, 0.0), 0.0)
    # no finite Gershgorin bound (the box is wide): bracket from above and let LDLᵀ decide
    t_hi = np.where(np.isfinite(t_hi), np.maximum(t_hi, t_lo), 4.0 * t_lo + 4.0)
    t_hi = round_up(t_hi * (1 + 1e-9) + 1e-12)   # a margin: the bracket is not borderline
    metrics_pd = (np.ones(N, dtype=bool) if structural
                  else _ldl_positive(N2, NG, NE) & _positive_definite(M1, N, k))
    finite &= metrics_pd
    forms = (N2, NG, NE, C2, CG, CE)
    positive = _positivity_test(*forms)
    t_hi, widened = _confirmed_top(t_lo, t_hi, finite, positive, forms)
    finite &= np.isfinite(t_hi)
    for _ in range(steps):
        t = np.where(finite, 0.5 * (t_lo + t_hi), 0.0)
        proved = positive(t) & finite
        t_hi = np.where(proved, t, t_hi)
        t_lo = np.where(proved, t_lo, t)
    with np.errstate(all="ignore"):
        lb = round_down(1.0 - t_hi)
    lb = np.where(np.isfinite(lb), lb, -np.inf)
    # where nothing is proved, weigh the symbols at the centre's ratio instead
    t_w = np.where(np.isfinite(t_hi), t_hi, t_lo)
    weight = _symbol_weights(CG, NG, t_w)
    # one more column: the error radii (the remainders of products and linearisations)
    with np.errstate(all="ignore"):
        rest = np.sqrt(np.sum(CE * CE, axis=(1, 2))) + np.abs(t_w) * np.sqrt(
            np.sum(NE * NE, axis=(1, 2)))
    weight = np.concatenate([weight, np.where(np.isfinite(rest), rest, 1.0)[:, None]], axis=1)
    return lb, weight, widened


def _confirmed_top(t_lo, t_hi, finite, positive, forms, widenings: int = 3):
    """The bracket's top, confirmed by the positivity test; ``∞`` where no try is.

    The top (Gershgorin/Weyl's bound of ``λ_max`` over the families, or the
    fallback ``4 t_lo + 4``) may be refused by the test, which loses at second
    order in the box's width (the LDLᵀ in affine arithmetic, or the 2×2
    closed form), while a larger top passes. Where it is refused, the top is
    widened to ``t_lo + 4^j (t_hi − t_lo)``, ``j = 1 … widenings``, and only
    those boxes are tested again. Sound whatever the tries: a top is kept
    only where the test confirms it, and ``t ≥ t_lo ≥ 0`` (which the
    structural case needs). ``positive`` is ``_positivity_test(*forms)``,
    passed in so that the bisection reuses it.

    Parameters
    ----------
    t_lo, t_hi : ndarray
        The bracket ``(B,)``.
    finite : ndarray
        Boxes whose forms are finite and whose metrics are positive definite.
    positive : callable
        The test of :func:`_positivity_test` for all the boxes.
    forms : tuple
        ``(N2, NG, NE, C2, CG, CE)``, for the test on a subset of the boxes.
    widenings : int
        Number of wider tops tried.

    Returns
    -------
    top : ndarray
        The confirmed top, or ``∞``.
    widened : ndarray of bool
        Boxes whose top was confirmed only after widening (a bound that may
        be loose: :func:`_bound` tries its other lower bounds of ``M`` there).
    """
    top = np.where(finite & positive(t_hi), t_hi, np.inf)
    widened = np.zeros(top.shape, dtype=bool)
    for j in range(1, widenings + 1):
        idx = np.flatnonzero(finite & np.isinf(top))
        if idx.size == 0:
            break
        t = t_lo[idx] + 4.0 ** j * (t_hi[idx] - t_lo[idx])   # any t: the test decides
        ok = _positivity_test(*(f[idx] for f in forms))(t)
        top[idx[ok]] = t[ok]
        widened[idx[ok]] = True
    return top, widened


def _symbol_weights(CG, NG, t):
    """How much each noise symbol widens the bound: Frobenius norms of the generators of
    ``P S Pᵀ`` and ``P M Pᵀ`` (already transformed by :func:`_transform_forms`)."""
    with np.errstate(all="ignore"):
        w = np.sqrt(np.sum(CG * CG, axis=(1, 2))) + np.abs(t)[:, None] * np.sqrt(
            np.sum(NG * NG, axis=(1, 2)))
    return np.where(np.isfinite(w), w, 1.0)


def box_bounds(problem: RateProblem, lo: np.ndarray, hi: np.ndarray) -> dict:
    """Rigorous lower bounds of the rate on a batch of boxes, and the rates at their centres.

    Parameters
    ----------
    problem : RateProblem
        Plant, metric and domain.
    lo, hi : ndarray, shape (N, d)
        The boxes in ``z = (x, u, r[, r̂])``.

    Returns
    -------
    dict
        ``lower`` (N,): lower bound of ``ρ`` over the box's domain points
        (``+inf`` when the box holds none, ``−inf`` when nothing is proved);
        ``empty`` (N,) bool: no domain point in the box; ``split`` (N,) int:
        coordinate to split next; ``lo``, ``hi`` (N, d): the boxes shrunk to
        their domain points (:func:`_contract`), which the bounds are for;
        ``centre_rate`` (N,): floating-point rate at the shrunk box's centre
        (NaN when its successor leaves ``X``).
    """
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    d, _, y_slots, _, _, _ = _slots(problem)
    D = problem.domain_box
    lo, hi, none = _contract_boxes(problem, lo, hi)
    rel_width = (hi - lo) / (D[:, 1] - D[:, 0])
    at_x, xn = _forms_at_state(problem, lo, hi)
    xl, empty, cut, bad = _successor(problem, xn, lo.shape[0], at_x["k"], y_slots, True)
    empty |= none & ~bad
    lower, weight = _bound(problem, at_x, xl, empty | bad)
    with np.errstate(invalid="ignore"):
        split = _split_choice(np.nan_to_num(weight), xn, cut, d, y_slots, rel_width)
    informed = np.isfinite(lower) & np.all(np.isfinite(weight[:, :d]), axis=1)
    # a box cut by the face: also bound it over all its points, successors kept correlated
    # with (x, u, r); both bounds are sound for its domain points, so the larger one holds.
    # Only where the face cuts off little of the successor's hull (_WHOLE_WORTH): elsewhere
    # the lifted bound is the larger one (a heuristic of cost; either choice is sound)
    idx = np.flatnonzero(cut & ~empty & ~bad & (_kept_share(problem, xn) >= _WHOLE_WORTH))
    if idx.size:
        sub = dict(at_x, N=idx.size, A=_take(at_x["A"], idx), B=_take(at_x["B"], idx),
                   K=_take(at_x["K"], idx), q=_take(at_x["q"], idx), M0=_take(at_x["M0"], idx),
                   lows=_take_lows(at_x["lows"], idx))
        whole, w2 = _bound(problem, sub, _take([xn], idx)[0], np.zeros(idx.size, dtype=bool))
        better = whole > lower[idx]
        lower[idx] = np.where(better, whole, lower[idx])
        whole_split = _split_choice(np.nan_to_num(w2), xn, np.zeros(idx.size, dtype=bool), d,
                                    y_slots, rel_width[idx])
        split[idx] = np.where(better, whole_split, split[idx])
        informed[idx] = np.where(better, np.all(np.isfinite(w2[:, :d]), axis=1), informed[idx])
    lower = np.where(bad, -np.inf, np.where(empty, np.inf, lower))
    # where the weights mean nothing, halve the longest side (relative to the domain)
    longest = np.argmax(rel_width, axis=1)
    split = np.where(informed & np.isfinite(lower), split, longest)
    return {"lower": lower, "empty": empty, "split": split, "lo": lo, "hi": hi,
            "centre_rate": centre_rates(problem, 0.5 * (lo + hi))}


# The bound over all points of a box cut by the face is tried only where every coordinate
# of the successor keeps at least this share of its hull inside X. Measured on 4 096 boxes
# of the paper pair's robust frontier: where a coordinate keeps less than 0.8 (62 % of the
# cut boxes) it was larger in 1 box of 1 339, by 1e-5; above 0.8 in 349 boxes of 806.
# It is tuned on that pair: the chemostat's nominal search to its tolerance needs 4-15 %
# more boxes with it (batches of 4 096 and 16 384 boxes), though each box costs less.
_WHOLE_WORTH = 0.8


def _kept_share(problem, xn) -> np.ndarray:
    """Per box, the smallest share of a successor coordinate's hull that lies inside ``X``."""
    X = problem.state_box
    lo, hi = _hull(xn)
    with np.errstate(all="ignore"):
        inside = np.minimum(hi, X[:, 1]) - np.maximum(lo, X[:, 0])
        part = np.where(hi > lo, np.maximum(inside, 0.0) / (hi - lo), 1.0)
    return np.min(np.where(np.isfinite(part), part, 1.0), axis=1)


def _forms_at_state(problem, lo, hi):
    """Forms of everything evaluated at ``x``: ``A``, ``B``, the metric's bounds, ``K``.

    Returns ``(at_x, xn)``: a dict of nested lists of forms (and ``N``, ``k``,
    ``q``) and the successor's correlated forms.
    """
    N = lo.shape[0]
    n, m, l = problem.n, problem.m, problem.l
    d, z_slots, y_slots, fresh_x, fresh_y, k = _slots(problem)
    z = Affine.from_box(lo, hi, z_slots, k)
    x, r = z[:n], z[n + m:n + m + l]
    q = z[n + m + l:] if problem.robust else r
    xn, A, B = _plant_forms(problem, z, N, k)
    lows, _, K = _metric(problem, x, q, fresh_x)
    at_x = {"A": _as_matrix(A, (n, n), N, k), "B": _as_matrix(B, (n, m), N, k),
            "K": _as_matrix(K, (m, n), N, k), "N": N, "k": k, "q": [q],
            "M0": _as_matrix(lows[0], (n, n), N, k), "lows": lows}
    return at_x, xn


def _plant_forms(problem, z, N, k):
    """``(x+, A, B)`` of the plant on the box's forms ``z``, with ``x+`` all forms."""
    n, m, l = problem.n, problem.m, problem.l
    xn, A, B = problem.plant(z[:n], z[n:n + m], z[n + m:n + m + l])
    # a structurally zero successor coordinate is a point form too
    xn = [_as_form(Interval.point(0.0) if isinstance(v, float) and v == 0.0 else v, N, k)
          for v in xn]
    return xn, A, B


def _take_lows(lows, idx):
    """The lower bounds of ``M(x)`` (entry lists, or the network's tangents) at ``idx``."""
    return lows.take(idx) if hasattr(lows, "take") else _take(lows, idx)


def _bound(problem, at_x, xl, skip):
    """Lower bounds and symbol weights on boxes, given the forms at ``x`` and of ``x+``.

    The products are formed in the frame of the congruence ``P`` chosen at the
    centre (:func:`_frame`): ``Ψ = Φ Pᵀ``, ``S = Ψᵀ M_up Ψ`` and ``P M_low Pᵀ``,
    so the remainders of the products are not magnified by ``P`` afterwards.
    ``skip`` marks boxes whose bound does not matter (no domain point, or NaN):
    no fallback bound is tried on them.
    """
    n, N, k = problem.n, at_x["N"], at_x["k"]
    fresh_y = _slots(problem)[4]
    M1s, M1_up, _ = _metric(problem, xl, at_x["q"][0], fresh_y)
    Phi = _add(at_x["A"], _matmul(at_x["B"], at_x["K"]))
    P = _frame(Phi, at_x["M0"], M1_up, N, k)
    Psi = _transpose(_congruent(P, _transpose(Phi)))
    if hasattr(M1_up, "forms"):    # the network's bound: shape its remainder for this Ψ
        M1_up = M1_up.forms(_remainder_costs(Psi, N, k))
    S = _symmetric(_sandwich(Psi, _symmetric_part(_as_matrix(M1_up, (n, n), N, k)), N, k))
    structural = _structurally_positive(problem)
    # M(x+) ≻ 0 needs a proof only when the metric is not positive by construction
    M1 = None if structural else _as_matrix(M1s[0], (n, n), N, k)
    lower, weight, widened = _rate_bound(_both_sides(P, _symmetric_part(at_x["M0"])), S, M1,
                                         N, k, structural)
    # further lower bounds of M(x), only where the tangent at the centre proves nothing or
    # only with a widened top (the weights stay those of the tangent at the centre: they
    # say what makes it fail); the largest bound is kept, each being sound
    idx = np.flatnonzero((~np.isfinite(lower) | widened) & ~skip)
    if idx.size and structural and len(at_x["lows"]) > 1:
        lows, S_idx = _take_lows(at_x["lows"], idx), _take(S, idx)
        for t in range(1, len(lows)):
            low = _symmetric_part(_as_matrix(lows[t], (n, n), idx.size, k))
            low = _both_sides(P[idx], low)
            lb, _, _ = _rate_bound(low, S_idx, None, idx.size, k, structural)
            lower[idx] = np.maximum(lower[idx], lb)
    return lower, weight


def _sandwich(Psi, M, N, k):
    """``Ψᵀ M Ψ`` as ``(R Ψ)ᵀ (R Ψ) + Ψᵀ (M − Rᵀ R) Ψ`` with ``Rᵀ R ≈`` the centre of ``M``.

    ``R`` is any float matrix (from the eigenvalues of ``M``'s centre, the
    negative ones dropped); the identity is exact because ``M − Rᵀ R`` is
    enclosed rigorously: its centre is the rounded difference and its error
    radius adds the rounding of both (``γ_n |R|ᵀ|R|`` for the product, ``u``
    of the difference). The square term keeps the metric's ill-conditioning
    inside the linear coefficients of ``R Ψ``, where directions that ``M``
    weighs little cancel, instead of in ``|Ψ|ᵀ |M| |Ψ|``.
    """
    n = len(M)
    Mc = _stack(M, N, k)[0]
    ok = np.all(np.isfinite(Mc), axis=(1, 2))
    lam, Q = np.linalg.eigh(np.where(ok[:, None, None], 0.5 * (Mc + np.swapaxes(Mc, 1, 2)),
                                     np.eye(n)))
    R = np.where(ok[:, None, None],
                 np.sqrt(np.maximum(lam, 0.0))[:, :, None] * np.swapaxes(Q, 1, 2), 0.0)
    T = np.swapaxes(R, 1, 2) @ R
    with np.errstate(all="ignore"):
        d = Mc - T
        rad = round_up(round_up(gamma(n + 1) * (np.abs(np.swapaxes(R, 1, 2)) @ np.abs(R)))
                       + round_up(_U_ * np.abs(d)) + _TINY_)
    M = [[v if isinstance(v, Affine) else _as_form(Interval.point(0.0), N, k) for v in row]
         for row in M]
    rest = [[Affine(d[:, i, j], M[i][j].G, round_up(M[i][j].e + rad[:, i, j]))
             for j in range(n)] for i in range(n)]
    W = _congruent(R, Psi)
    return _add(_matmul(_transpose(W), W), _matmul(_transpose(Psi), _matmul(rest, Psi)))


def _frame(Phi, M0, M1_up, N, k) -> np.ndarray:
    """The congruence ``P`` of the centres (:func:`_congruence`), identity where it fails.

    ``P`` is a float matrix; any invertible one keeps ``t M − S ≻ 0`` as it is,
    and a singular one cannot prove it (the transformed matrix is singular).
    """
    n = len(Phi)
    up = M1_up.core if hasattr(M1_up, "core") else M1_up
    Pc = _stack(Phi, N, k)[0]
    Sc = np.swapaxes(Pc, 1, 2) @ _stack(_as_matrix(up, (n, n), N, k), N, k)[0] @ Pc
    P = _congruence(_stack(M0, N, k)[0], Sc)
    return np.where(np.all(np.isfinite(P), axis=(1, 2))[:, None, None], P, np.eye(n))


def _congruent(P, A):
    """``P A`` for float matrices ``P`` (N, r, n) and a nested list ``A`` (n × c) of forms."""
    out = []
    for i in range(P.shape[1]):
        row = []
        for j in range(len(A[0])):
            acc = 0.0
            for b in range(len(A)):
                a = A[b][j]
                if isinstance(a, Affine):
                    term = a.scale(P[:, i, b])
                    acc = term if isinstance(acc, float) else acc + term
            row.append(acc)
        out.append(row)
    return out


def _both_sides(P, A):
    """``P A Pᵀ`` for a nested list of forms ``A``."""
    return _transpose(_congruent(P, _transpose(_congruent(P, A))))


def _symmetric_part(A):
    """``(A + Aᵀ)/2`` of a nested list of forms: the part every quadratic form sees.

    The contraction condition ``δᵀ Ω δ > 0`` depends only on the symmetric
    parts of the metrics, and every later step (the frame's products, the
    pencil's entry ``(1, 0)``) assumes symmetric matrices; for a metric that
    is symmetric already the two forms are equal and are kept as they are.
    """
    n = len(A)
    out = [list(row) for row in A]
    for i in range(n):
        for j in range(i + 1, n):
            a, b = A[i][j], A[j][i]
            if a is b or (isinstance(a, float) and isinstance(b, float) and a == b) or (
                    isinstance(a, Affine) and isinstance(b, Affine) and np.array_equal(a.c, b.c)
                    and np.array_equal(a.G, b.G) and np.array_equal(a.e, b.e)):
                continue
            half = _add([[a]], [[b]])[0][0]
            half = half.scale(0.5) if isinstance(half, Affine) else 0.5 * half
            out[i][j] = out[j][i] = half
    return out


def _symmetric(S):
    """A symmetric matrix of forms: each pair ``S_ij``, ``S_ji`` takes the narrower form.

    Both enclose the same exact value (``Ψᵀ M_up Ψ`` is symmetric at every
    point), computed in two orders, so either is sound for both entries.
    """
    n = len(S)
    out = [list(row) for row in S]
    for i in range(n):
        for j in range(i + 1, n):
            a, b = S[i][j], S[j][i]
            if not (isinstance(a, Affine) and isinstance(b, Affine)):
                continue
            use = a.radius() <= b.radius()
            out[i][j] = out[j][i] = Affine(np.where(use, a.c, b.c),
                                           np.where(use[:, None], a.G, b.G),
                                           np.where(use, a.e, b.e))
    return out


def _remainder_costs(Psi, N, k) -> np.ndarray:
    """``α_i = ‖row_i(Ψ_c)‖²`` (``Ψ = Φ Pᵀ`` at the box centres), shape (N, n).

    A diagonal term ``D`` added to ``M(x+)`` adds ``Ψᵀ D Ψ`` to the pencil in
    the frame where ``M(x) ≈ I``; its trace is ``Σ_i α_i D_i``: the weights
    with which :meth:`ccm_casadi.network_bounds._Upper.forms` shapes the bound
    of ``ΔL ΔLᵀ``. A heuristic only (plain floats): any value is sound.
    """
    Yc = _stack(Psi, N, k)[0]
    alpha = np.sum(Yc * Yc, axis=2)
    return np.where(np.all(np.isfinite(alpha), axis=1)[:, None], alpha, 1.0)


# Tangent points θ L_c of the network's lower bounds of M(x) (NetworkProgram._loewner):
# the centre's tangent first; the others where it proves nothing (M steep in the box).
_THETAS = (1.0, 0.5, 0.0)


def _metric(problem, x, q, fresh):
    """``(M_lows, M_up, K)``: forms with ``M_low ⪯ M ⪯ M_up`` at every point of the box.

    A layered network gives Loewner-order bounds of its ``m I + L Lᵀ``
    (:meth:`ccm_casadi.network_bounds.NetworkProgram._loewner`), one lower
    bound per tangent point of :data:`_THETAS`, and moves its output errors to
    ``fresh``; any other metric gives one enclosure ``M`` (a form that
    contains ``M``'s value is both bounds).
    """
    if fresh is None:
        M, K = problem.metric(x, q)
        return [M], M, K
    return problem.metric(x, q, fresh=fresh, loewner=_THETAS)


def _structurally_positive(problem) -> bool:
    """Whether ``M = m I + L Lᵀ`` with ``m > 0``: positive definite at every point."""
    return float(getattr(problem.metric, "m_floor", 0.0)) > 0.0


def _split_choice(weight, xn, cut, d, y_slots, rel_width):
    """Coordinate to split: the one whose halving should narrow the bound most.

    Each coordinate's score is its own symbol's weight (the linear part of the
    bound's spread), plus its share of the lifted successor's weight (in
    proportion to its part in the successor's correlated forms ``xn``), plus
    a share of the nonlinear part (the network's fresh error symbols and the
    error radii, last column of ``weight``) in proportion to its width
    relative to the domain: halving any coordinate shrinks remainders.
    """
    w = weight[:, :d].copy()
    if np.any(cut):
        for j, s in enumerate(y_slots):
            share = np.abs(xn[j].G[:, :d]) if isinstance(xn[j], Affine) else 0.0
            total = np.sum(share, axis=1, keepdims=True) + 1e-300
            w += np.where(cut[:, None], weight[:, s:s + 1] * share / total, 0.0)
    nonlinear = np.sum(weight[:, d + len(y_slots):], axis=1, keepdims=True)
    w += nonlinear * rel_width ** 2 / (np.sum(rel_width ** 2, axis=1, keepdims=True) + 1e-300)
    return np.argmax(w, axis=1)


def centre_rates(problem: RateProblem, Z: np.ndarray) -> np.ndarray:
    """Floating-point rate at points ``z`` (NaN where the successor leaves ``X``).

    Parameters
    ----------
    problem : RateProblem
        Plant, metric and domain.
    Z : ndarray, shape (N, d)
        Points ``(x, u, r[, r̂])``.

    Returns
    -------
    ndarray, shape (N,)
    """
    from .certificate import casadi_metric_batch

    n, m, l = problem.n, problem.m, problem.l
    X, U, R = Z[:, :n], Z[:, n:n + m], Z[:, n + m:n + m + l]
    Q = Z[:, n + m + l:] if problem.robust else R
    N = Z.shape[0]
    xn, A, B = (np.array(v) for v in problem.function("plant").map(N)(X.T, U.T, R.T))
    xn = xn.T
    A = A.reshape(n, N, n).transpose(1, 0, 2)
    B = B.reshape(n, N, m).transpose(1, 0, 2)
    metric = casadi_metric_batch(problem.function("metric"))
    M0, K = metric(X, Q)
    M1, _ = metric(xn, Q)
    box = problem.state_box
    inside = np.all((xn >= box[:, 0]) & (xn <= box[:, 1]), axis=1)
    return np.where(inside, point_rates(M0, M1, A, B, K), np.nan)


@dataclass
class VerificationResult:
    """Outcome of :func:`verify`.

    Attributes
    ----------
    verified_beta : float
        Largest rate proved over the whole continuous domain (a sound lower bound
        of the minimum rate; ``−inf`` if nothing could be proved).
    falsified_worst : float
        Smallest rate found at a concrete domain point (sampled: an upper bound).
    worst_point : dict
        That point: ``x``, ``u``, ``r`` (and ``r_hat`` for the robust domain).
    gap : float
        ``falsified_worst − verified_beta``.
    target : float or None
        Rate that was to be proved, if any.
    proved : bool or None
        Whether ``verified_beta ≥ target`` (None without a target).
    boxes : int
        Boxes evaluated.
    frontier : int
        Boxes left at the end (their smallest bound is ``verified_beta``).
    discharged : int
        Boxes found to hold no domain point (their successor leaves ``X``).
    rounds : int
        Branch-and-bound rounds.
    seconds : float
        Wall time.
    stopped : str
        ``"tolerance"``, ``"target proved"``, ``"target refuted"`` or ``"budget"``.
    robust : bool
        Robust domain (Proposition 1) or nominal.
    history : list of dict
        Per round: boxes so far, verified β, sampled worst.
    lowest : dict
        The frontier's lowest boxes at the end (``keep_lowest`` of :func:`verify`):
        arrays ``lo``, ``hi`` (rows of domain coordinates, as bounded) and
        ``lower`` (their bounds), lowest first; empty by default.
    """

    verified_beta: float
    falsified_worst: float
    worst_point: dict
    gap: float
    target: float | None
    proved: bool | None
    boxes: int
    frontier: int
    discharged: int
    rounds: int
    seconds: float
    stopped: str
    robust: bool
    history: list = field(default_factory=list)
    lowest: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        """Plain-data form for ``summary.json``."""
        return {k: getattr(self, k) for k in (
            "verified_beta", "falsified_worst", "worst_point", "gap", "target", "proved",
            "boxes", "frontier", "discharged", "rounds", "seconds", "stopped", "robust")}


def _point_dict(problem, z) -> dict:
    n, m, l = problem.n, problem.m, problem.l
    out = {"x": z[:n].tolist(), "u": z[n:n + m].tolist(), "r": z[n + m:n + m + l].tolist()}
    if problem.robust:
        out["r_hat"] = z[n + m + l:].tolist()
    return out


def _bisect(lo, hi, dims):
    """Both halves of each box along its coordinate ``dims``: arrays (2B, d), pairs adjacent."""
    idx = np.arange(lo.shape[0])
    mid = 0.5 * (lo[idx, dims] + hi[idx, dims])
    left_hi, right_lo = hi.copy(), lo.copy()
    left_hi[idx, dims] = mid
    right_lo[idx, dims] = mid
    return (np.stack([lo, right_lo], axis=1).reshape(-1, lo.shape[1]),
            np.stack([left_hi, hi], axis=1).reshape(-1, lo.shape[1]))


def verify(problem: RateProblem, *, target: float | None = None, tol: float = 2e-3,
           max_boxes: int = 2_000_000, batch: int = 4096, chunk: int = 1024, client=None,
           initial_split: int = 4, progress=None, upper=None,
           keep_lowest: int = 0) -> VerificationResult:
    """Branch and bound for a sound lower bound of the contraction rate over the domain.

    Parameters
    ----------
    problem : RateProblem
        Plant, metric and domain (:func:`rate_problem`).
    target : float, optional
        Stop as soon as this rate is proved everywhere, or refuted at a point.
    tol : float
        Stop when every remaining box's bound is within ``tol`` of the sampled worst rate.
    max_boxes : int
        Budget of box evaluations.
    batch : int
        Boxes split per round (the ``batch`` lowest bounds).
    chunk : int
        Boxes per task; fixed, so results do not depend on the workers.
    client : dask.distributed.Client, optional
        Evaluate the chunks on this cluster; in this process when None.
    initial_split : int
        Each coordinate is first cut into this many equal parts (fewer when
        ``initial_split ** d`` would exceed an eighth of ``max_boxes``).
    progress : callable, optional
        Receives a progress line every ten seconds.
    upper : tuple of (float, ndarray), optional
        A rate already found at a domain point and that point ``z`` (e.g. the
        falsifier's), so that the search aims at the right level from the start.
    keep_lowest : int
        Return this many of the frontier's lowest boxes below the goal
        (``VerificationResult.lowest``), e.g. for training where a rate is not
        yet proved.

    Returns
    -------
    VerificationResult
    """

    t0 = time.perf_counter()
    handle = share(problem, client)
    D = problem.domain_box
    d = D.shape[0]
    # the first partition must leave room in the budget (4⁹ boxes would exceed 200 000)
    while initial_split > 1 and initial_split ** d > max(1, max_boxes // 8):
        initial_split -= 1
    axes = [np.linspace(a, b, initial_split + 1) for a, b in D]
    grids = np.meshgrid(*[np.arange(initial_split)] * d, indexing="ij")
    cells = np.stack([g.reshape(-1) for g in grids], axis=1)
    lo = np.stack([axes[j][cells[:, j]] for j in range(d)], axis=1)
    hi = np.stack([axes[j][cells[:, j] + 1] for j in range(d)], axis=1)
    res = map_chunks(box_bounds, handle, lo, hi, chunk, client)
    state = _State(problem, res)
    if upper is not None and np.isfinite(upper[0]) and upper[0] < state.upper:
        state.upper, state.worst = float(upper[0]), np.asarray(upper[1], dtype=float)
    rounds, stopped, last_said = 0, "budget", time.perf_counter()
    while True:
        goal = state.goal(target, tol)
        if state.frontier_lb.size == 0 or state.frontier_lb.min() >= goal:
            stopped = ("target proved" if target is not None and state.upper >= target
                       else "tolerance")
            break
        if target is not None and state.upper < target:
            stopped = "target refuted"
            break
        if state.boxes >= max_boxes:
            break
        pick = state.pick(goal, min(batch, max(1, (max_boxes - state.boxes) // 2)))
        clo, chi = _bisect(state.lo[pick], state.hi[pick], state.split[pick])
        res = map_chunks(box_bounds, handle, clo, chi, chunk, client)
        state.replace(pick, res)
        rounds += 1
        state.history.append({"boxes": state.boxes, "verified_beta": state.lower(),
                              "falsified_worst": state.upper,
                              "seconds": time.perf_counter() - t0})
        if progress is not None and time.perf_counter() - last_said > 10.0:
            last_said = time.perf_counter()
            progress(f"    {state.boxes} boxes, {time.perf_counter() - t0:.0f} s: proved ≥ "
                     f"{lower_text(state.lower())}, worst seen {state.upper:.4f}")
    vb = state.lower()
    lowest = {}
    if keep_lowest > 0:
        pick = state.pick(state.goal(target, tol), int(keep_lowest))
        lowest = {"lo": state.lo[pick].copy(), "hi": state.hi[pick].copy(),
                  "lower": state.frontier_lb[pick].copy()}
    return VerificationResult(
        verified_beta=vb, falsified_worst=state.upper,
        worst_point=_point_dict(problem, state.worst) if state.worst is not None else {},
        gap=state.upper - vb, target=target,
        proved=None if target is None else bool(vb >= target), boxes=state.boxes,
        frontier=int(state.frontier_lb.size), discharged=state.discharged, rounds=rounds,
        seconds=time.perf_counter() - t0, stopped=stopped, robust=problem.robust,
        history=state.history, lowest=lowest)


class _State:
    """The frontier of boxes with their bounds, and the best concrete point seen.

    The frontier lives in arrays with spare capacity: a round writes the kept
    halves into the slots of the boxes it split and appends the rest, so its
    cost grows with the batch, not with the frontier (which reaches millions
    of boxes while the workers wait). Every box carries its birth number (the
    order in which boxes were added), and ties are broken by it: the boxes
    picked are exactly those of a frontier kept in birth order.
    """

    def __init__(self, problem, res):
        self.problem = problem
        self.boxes, self.discharged = 0, 0
        self.upper, self.worst = np.inf, None
        self.history = []
        d = res["lo"].shape[1]
        self.size, self._born = 0, 0
        self._lo, self._hi = np.zeros((0, d)), np.zeros((0, d))
        self._lb, self._split = np.zeros(0), np.zeros(0, dtype=int)
        self._birth = np.zeros(0, dtype=np.int64)
        self._add(res)

    lo = property(lambda self: self._lo[:self.size])
    hi = property(lambda self: self._hi[:self.size])
    frontier_lb = property(lambda self: self._lb[:self.size])
    split = property(lambda self: self._split[:self.size])
    birth = property(lambda self: self._birth[:self.size])

    def _kept(self, res):
        """Count the boxes and the discharged ones, update the worst point; the kept rows."""
        lo, hi = res["lo"], res["hi"]   # the boxes as bounded: shrunk to their domain points
        self.boxes += lo.shape[0]
        rates = res["centre_rate"]
        if np.any(np.isfinite(rates)):
            i = int(np.nanargmin(rates))
            if rates[i] < self.upper:
                self.upper, self.worst = float(rates[i]), 0.5 * (lo[i] + hi[i])
        keep = ~res["empty"]
        self.discharged += int(np.sum(~keep))
        m = int(np.sum(keep))
        birth = self._born + np.arange(m, dtype=np.int64)
        self._born += m
        return lo[keep], hi[keep], res["lower"][keep], res["split"][keep], birth

    def _arrays(self) -> tuple:
        """The frontier's arrays, whole capacity, in the order of :meth:`_kept`'s rows."""
        return self._lo, self._hi, self._lb, self._split, self._birth

    def _write(self, slots, rows):
        for array, values in zip(self._arrays(), rows, strict=True):
            array[slots] = values

    def _append(self, rows):
        m = rows[0].shape[0]
        if self.size + m > self._lb.size:
            cap = max(self.size + m, int(1.5 * self._lb.size) + 1024)
            self._lo, self._hi, self._lb, self._split, self._birth = (
                np.concatenate([a[:self.size], np.zeros((cap - self.size,) + a.shape[1:],
                                                        dtype=a.dtype)])
                for a in self._arrays())
        self._write(slice(self.size, self.size + m), rows)
        self.size += m

    def _add(self, res):
        self._append(self._kept(res))

    def lower(self) -> float:
        return float(self.frontier_lb.min()) if self.size else float("inf")

    def goal(self, target, tol) -> float:
        return target if target is not None else self.upper - tol

    def pick(self, goal, count):
        """The ``count`` lowest boxes below ``goal``, lowest first (ties by birth).

        The same boxes in the same order as a stable sort of the frontier in
        birth order, found by a partition (linear, not ``n log n``).
        """
        lb, birth = self.frontier_lb, self.birth
        cand = np.flatnonzero(lb < goal)
        if cand.size > count:
            kth = np.partition(lb[cand], count - 1)[count - 1]
            less = cand[lb[cand] < kth]
            ties = cand[lb[cand] == kth]
            ties = ties[np.argsort(birth[ties], kind="stable")][:count - less.size]
            cand = np.concatenate([less, ties])
        return cand[np.lexsort((birth[cand], lb[cand]))]

    def replace(self, pick, res):
        """Remove the boxes ``pick`` and add the results of their halves (:func:`_bisect`)."""
        # a half of a box lies in the box, so the box's bound holds for it too (_bisect
        # returns the two halves of each picked box next to each other)
        inherited = np.repeat(self.frontier_lb[pick], 2)
        res = dict(res, lower=np.where(res["empty"], res["lower"],
                                       np.maximum(res["lower"], inherited)))
        rows = self._kept(res)
        holes = np.sort(pick)
        m = rows[0].shape[0]
        fill = min(m, holes.size)
        self._write(holes[:fill], tuple(r[:fill] for r in rows))
        if m >= holes.size:
            self._append(tuple(r[fill:] for r in rows))
            return
        # fewer halves kept than boxes split: move the last boxes into the remaining holes
        holes = holes[fill:]
        end = self.size - holes.size
        movers = np.setdiff1d(np.arange(end, self.size), holes, assume_unique=True)
        targets = holes[holes < end]
        self._write(targets, tuple(a[movers] for a in self._arrays()))
        self.size = end
