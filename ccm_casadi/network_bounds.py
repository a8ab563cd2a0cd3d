"""Affine enclosures of the metric network ``(M, K)`` computed layer by layer.

The same bounds as walking the network's CasADi graph
(:class:`ccm_casadi.graph.GraphProgram`), but each layer is one matrix
product on arrays of affine forms instead of hundreds of scalar instructions.
A test checks that both enclose the same values.

Soundness of a layer ``W h + b``: the centre and each noise coefficient are
dot products of length ``w`` (the layer's input width), whose rounding error
is at most ``γ_{w+1}`` times the sum of the absolute terms (Higham, Thm 3.1,
for any summation order, so BLAS may order them as it likes); that bound and
``|W| e`` are added to the error radius, rounded up. The ``tanh`` of each unit
uses :meth:`ccm_casadi.affine.Affine.tanh`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .affine import Affine
from .interval import gamma, round_down, round_up

_TINY = np.finfo(float).smallest_subnormal

__all__ = ["NetworkProgram"]


@dataclass(frozen=True)
class NetworkProgram:
    """The metric network as plain data, evaluated on affine forms.

    Parameters
    ----------
    layers : tuple of (ndarray, ndarray)
        ``(W, b)`` of each layer, input to output; ``tanh`` after all but the last.
    lo, hi : ndarray
        Normalisation box of the inputs ``(x, r)``.
    n, m : int
        State and input dimensions.
    m_floor : float
        ``m`` of ``M = m I + L Lᵀ``.
    fresh_depth : int
        How many of the last layers (the output layer first) move their error
        terms onto noise symbols of their own when ``fresh`` is given. Measured
        on the paper's 3×15 network: on boxes of 4 % of the domain the median
        gap between the bound and the sampled minimum is 0.30 with 1, 0.11 with
        3 and 0.086 with 4 layers, for 1×, 2.7× and 5.6× the time. With the
        cheaper arithmetic of verifier version 7 the fourth layer costs only
        about 10 % more per box, and the search needs far fewer boxes
        (``benchmarks/bench_verify.py``, 700 000 boxes on 2 workers: proved
        0.2428 instead of 0.2010; level 0.2178 after 509 k instead of 872 k
        boxes), so :meth:`from_network` moves the errors of up to 4 layers.
    """

    layers: tuple
    lo: np.ndarray
    hi: np.ndarray
    n: int
    m: int
    m_floor: float

    @classmethod
    def from_network(cls, network, weights) -> "NetworkProgram":
        """The program of a :class:`~ccm_casadi.network.MetricNetwork` with its weights.

        Parameters
        ----------
        network : MetricNetwork
            Architecture.
        weights : array_like
            Flat weights.

        Returns
        -------
        NetworkProgram
        """
        theta = np.asarray(weights, dtype=float)
        layers = tuple((np.array(W).reshape(o, a, order="F"), np.array(b))
                       for W, b, a, o in network._layers(theta))
        lo = np.concatenate([network.x_box[:, 0], network.r_box[:, 0]])
        hi = np.concatenate([network.x_box[:, 1], network.r_box[:, 1]])
        return cls(layers, lo, hi, network.n, network.m, float(network.m_floor),
                   min(4, len(layers)))

    fresh_depth: int = 1

    @property
    def n_outputs(self) -> int:
        """Noise symbols one evaluation needs for its errors (see ``fresh_depth``)."""
        return sum(W.shape[0] for W, _ in self.layers[len(self.layers) - self.fresh_depth:])

    def __call__(self, x: list, r: list, fresh=None, loewner: tuple = ()) -> tuple:
        """Enclosures of ``M`` and ``K`` (column-major entry lists, like a graph's outputs).

        Parameters
        ----------
        x, r : list of Affine
            Scalar forms of the state and parameter entries.
        fresh : sequence of int, optional
            Noise symbols (one per network output, unused elsewhere) that take
            over the outputs' error terms. The error ``e_j η_j`` of output ``j``
            is one unknown value per point, so writing it on a symbol of its
            own is the same set of values; unlike a bare error radius, the
            symbol is shared by every later use of that output, so the errors
            of ``L`` cancel in ``M = m I + L Lᵀ`` along its small eigenvalue
            (where the metric's conditioning would otherwise amplify them).
        loewner : tuple of float
            When given, return Loewner-order bounds of ``M`` instead of an
            enclosure (:meth:`_loewner`): a lower bound for each tangent
            point ``θ L_c`` listed (``θ`` in ``[0, 1]``), an upper bound and ``K``.

        Returns
        -------
        tuple of list of Affine
            ``M`` (n·n entries) and ``K`` (m·n entries), column-major; with
            ``loewner``, the list of lower bounds, ``M_up`` and ``K``.
        """
        inputs = list(x) + list(r)
        scaled = [v.shift(-lo).scale(2.0 / (hi - lo)).shift(-1.0)
                  for v, lo, hi in zip(inputs, self.lo, self.hi, strict=True)]
        G = np.stack([v.G for v in scaled], axis=1)
        k = G.shape[-1]
        fresh = list(fresh) if fresh is not None else []
        if fresh and len(fresh) != self.n_outputs:
            raise ValueError(f"fresh needs {self.n_outputs} unused noise symbols")
        # compute on the live noise symbols only: the inputs' at first, then each layer's
        # fresh ones as it takes them over (a column that is zero stays zero through a layer),
        # and expand to all k symbols at the end
        cols = np.flatnonzero(np.any(G != 0, axis=(0, 1)))
        if np.intersect1d(cols, fresh).size:
            raise ValueError("the noise symbols for the errors are already in use")
        h = Affine(np.stack([v.c for v in scaled], axis=1), G[..., cols],
                   np.stack([v.e for v in scaled], axis=1))
        cols = list(cols)
        first_fresh = len(self.layers) - self.fresh_depth
        for i, (W, b) in enumerate(self.layers):
            moves = bool(fresh) and i >= first_fresh
            h = _linear(h, W, b, extra=W.shape[0] if moves else 0)
            if i < len(self.layers) - 1:
                h = h.tanh()
            if moves:
                width = h.c.shape[1]
                h, cols, fresh = _errors_to_symbols(h), cols + fresh[:width], fresh[width:]
        if loewner:
            return self._loewner(h, loewner, cols, k)
        return self._matrices(h, cols, k)

    def _factor(self, h: Affine) -> tuple:
        """``L`` (nested lists of forms, zeros above the diagonal) and ``K``'s entries."""
        n, m = self.n, self.m
        entry = [Affine(h.c[:, j], h.G[:, j], h.e[:, j]) for j in range(h.c.shape[1])]
        L, k = [[0.0] * n for _ in range(n)], 0
        for i in range(n):
            for j in range(i + 1):
                L[i][j] = entry[k]
                k += 1
        K = [entry[k + a + b * n] for a in range(n) for b in range(m)]  # K[b][a], column-major
        return L, K

    def _loewner(self, h: Affine, thetas, cols, k) -> tuple:
        """Affine families ``M_low ⪯ M ⪯ M_up`` at every point (Loewner order), and ``K``.

        Write ``L = L_c + ΔL`` with ``L_c`` the centres (a split that is exact
        in floating point: ``ΔL`` keeps the generators and the error with a
        zero centre). ``L ↦ L Lᵀ`` is matrix convex, so its tangent at any
        ``L₀`` is below it: ``(L − L₀)(L − L₀)ᵀ ⪰ 0`` gives
        ``L Lᵀ ⪰ L₀ Lᵀ + L L₀ᵀ − L₀ L₀ᵀ``. With ``L₀ = θ L_c`` that is
        ``(2θ − θ²) L_c L_cᵀ + θ (L_c ΔLᵀ + ΔL L_cᵀ)``, linear in ``ΔL``;
        ``θ = 1`` is the tangent at the centre, ``θ = 0`` is ``M ⪰ m I``.
        Above: ``L Lᵀ = L_c L_cᵀ + L_c ΔLᵀ + ΔL L_cᵀ + ΔL ΔLᵀ`` with
        ``ΔL ΔLᵀ ⪯ σ² I`` (:func:`_square_norm_bound`) or ``⪯ diag(D)``
        (:func:`_weighted_diagonal_bound`), whichever the caller's weights
        favour (:class:`_Upper`). Unlike the entrywise product, the quadratic
        remainder never lowers ``M``: where ``L ≈ 0`` (``M`` at its floor
        ``m I``) this keeps the bound tight. The centre products ``L_c L_cᵀ`` are point dot products
        (their rounding, ``γ`` of the terms' magnitudes, becomes the error
        radius) and ``L_c ΔLᵀ`` are scaled forms (:meth:`Affine.scale`), so no
        product of two forms is needed.
        """
        n = self.n
        if any(not 0.0 <= t <= 1.0 or t * 256.0 != int(t * 256.0) for t in thetas):
            raise ValueError("each θ must be a multiple of 1/256 in [0, 1] (so 2θ − θ² is exact)")
        L, K = self._factor(h)
        D = [[0.0 if isinstance(v, float) else Affine(np.zeros_like(v.c), v.G, v.e)
              for v in row] for row in L]
        radii = [[D[i][q].radius() if q <= i else 0.0 for q in range(n)] for i in range(n)]
        square = _symmetric_entries(n, lambda i, j: _point_dot(
            [L[i][q].c for q in range(j + 1)], [L[j][q].c for q in range(j + 1)], h.G.shape[-1]))
        linear = _symmetric_entries(n, lambda i, j: _total(
            [D[j][q].scale(L[i][q].c) + D[i][q].scale(L[j][q].c) for q in range(j + 1)]))
        core = _symmetric_entries(n, lambda i, j: (square[i + j * n] + linear[i + j * n]).shift(
            self.m_floor) if i == j else square[i + j * n] + linear[i + j * n])
        square, linear, core, K = ([_expand(v, cols, k) for v in forms]
                                   for forms in (square, linear, core, K))
        return _Tangents(square, linear, self.m_floor, n, tuple(thetas)), _Upper(core, radii), K

    def _matrices(self, h: Affine, cols, k) -> tuple:
        n = self.n
        L, K = self._factor(h)

        def entry(i, j):
            acc = _total([L[i][q] * L[j][q] for q in range(j + 1)])
            return acc.shift(self.m_floor) if i == j else acc
        return ([_expand(v, cols, k) for v in _symmetric_entries(n, entry)],
                [_expand(v, cols, k) for v in K])


class _Tangents:
    """The lower bounds ``m I + (2θ − θ²) L_c L_cᵀ + θ (L_c ΔLᵀ + ΔL L_cᵀ)``, one per θ.

    A sequence: item ``i`` is the bound for ``thetas[i]`` (column-major forms),
    computed when asked for; :meth:`take` restricts it to some boxes first, so
    a fallback bound costs only where it is used.
    """

    def __init__(self, square, linear, m_floor, n, thetas):
        self.square, self.linear, self.m_floor, self.n = square, linear, m_floor, n
        self.thetas = thetas

    def __len__(self):
        return len(self.thetas)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        theta, n = self.thetas[i], self.n
        a = 2.0 * theta - theta * theta

        def entry(r, c):
            sq, li = self.square[r + c * n], self.linear[r + c * n]
            low = (sq.scale(a) + li.scale(theta)) if theta > 0 else sq.scale(0.0)
            return low.shift(self.m_floor) if r == c else low
        return _symmetric_entries(n, entry)

    def take(self, idx):
        """The same bounds on the boxes ``idx`` only."""
        n = self.n
        return _Tangents(_symmetric_entries(n, lambda r, c: self.square[r + c * n][idx]),
                         _symmetric_entries(n, lambda r, c: self.linear[r + c * n][idx]),
                         self.m_floor, n, self.thetas)


def _symmetric_entries(n: int, entry) -> list:
    """Column-major entries of a symmetric ``n × n`` matrix, ``entry(i, j)`` called for ``i ≥ j``.

    The entry ``(j, i)`` is the same object as ``(i, j)``: each off-diagonal
    value is computed once (both orders give the same floats), and the
    verifier sees at once that the matrix is symmetric.
    """
    lower = {(i, j): entry(i, j) for j in range(n) for i in range(j, n)}
    return [lower[(max(i, j), min(i, j))] for j in range(n) for i in range(n)]


class _Upper:
    """The upper bound ``M_up = core + (bound of ΔL ΔLᵀ)`` of :meth:`NetworkProgram._loewner`.

    ``core = m I + L_c L_cᵀ + L_c ΔLᵀ + ΔL L_cᵀ`` (column-major forms) and
    ``radii`` (``R_iq ≥ |ΔL_iq|``, lower triangular) are kept apart, so the
    caller can choose per box how to bound the quadratic remainder: ``σ² I``
    or a diagonal ``D`` shaped by weights (:meth:`forms`).
    """

    def __init__(self, core, radii):
        self.core, self.radii = core, radii

    @property
    def n(self) -> int:
        """Size of the matrix."""
        return len(self.radii)

    def forms(self, alpha=None) -> list:
        """``M_up`` as column-major forms.

        Parameters
        ----------
        alpha : ndarray, shape (N, n), optional
            How much each diagonal entry of the remainder's bound costs the
            caller (non-negative; e.g. ``‖row_i(Φ P)‖²``). Without it the
            bound is ``σ² I``; with it, per box, whichever of ``σ² I`` and the
            weighted ``diag(D)`` (weights ``√α_i``) has the smaller
            ``Σ_i α_i D_i``. Any choice is sound; ``alpha`` only picks one.

        Returns
        -------
        list of Affine
        """
        n = self.n
        sigma2 = _square_norm_bound(self.radii)
        diag = [sigma2] * n
        if alpha is not None:
            alpha = np.asarray(alpha, float)
            weighted = _weighted_diagonal_bound(self.radii, np.sqrt(alpha))
            with np.errstate(all="ignore"):
                better = sum(a * d for a, d in zip(alpha.T, weighted, strict=True)) < sigma2 * \
                    np.sum(alpha, axis=1)
            diag = [np.where(better, d, sigma2) for d in weighted]
        return [v.shift(diag[e // (n + 1)]) if e % (n + 1) == 0 else v
                for e, v in enumerate(self.core)]


def _weighted_diagonal_bound(R: list, w) -> list:
    """``D`` with ``A Aᵀ ⪯ diag(D)`` for every ``A`` with ``|A_iq| ≤ R_iq`` (rounded up).

    ``Q = A Aᵀ`` has ``Q_ii ≤ (R Rᵀ)_ii`` and ``|Q_ij| ≤ (R Rᵀ)_ij``. For
    positive weights ``w``, ``W⁻¹ (diag(D) − Q) W`` (``W = diag(w)``) has the
    eigenvalues of ``diag(D) − Q``, and by Gershgorin they are at least
    ``min_i (D_i − Q_ii − Σ_{j≠i} |Q_ij| w_j / w_i)``, which is ``≥ 0`` for
    ``D_i = (R Rᵀ)_ii + Σ_{j≠i} (R Rᵀ)_ij w_j / w_i``. The weights are any
    positive floats (non-finite or tiny ones are replaced), and every product,
    ratio and sum is rounded up. The Perron vector of ``R Rᵀ`` gives
    ``D_i = ‖R‖₂²``, the isotropic bound; other weights move the bound to the
    diagonal entries where it costs the caller least.

    Parameters
    ----------
    R : list of list
        Lower-triangular radii (arrays of shape (N,), or the float 0.0).
    w : ndarray, shape (N, n)
        Weights.

    Returns
    -------
    list of ndarray
        ``D_i``, shape (N,) each.
    """
    n = len(R)
    w = np.asarray(w, float)
    with np.errstate(all="ignore"):
        top = np.max(np.where(np.isfinite(w), w, 0.0), axis=1, keepdims=True)
        w = np.where(np.isfinite(w) & (w > 1e-6 * top) & (top > 0), w,
                     np.where(top > 0, 1e-6 * top, 1.0))

    def gram(i, j):          # an upper bound of Σ_q R_iq R_jq
        terms = [round_up(R[i][q] * R[j][q]) for q in range(n)
                 if not (isinstance(R[i][q], float) and R[i][q] == 0.0
                         or isinstance(R[j][q], float) and R[j][q] == 0.0)]
        if not terms:
            return 0.0
        return round_up(sum(terms) * (1 + gamma(len(terms) + 1)) + _TINY)

    out = []
    for i in range(n):
        terms = [gram(i, i)]
        for j in range(n):
            if j != i:
                terms.append(round_up(gram(i, j) * round_up(w[:, j] / w[:, i])))
        out.append(round_up(sum(terms) * (1 + gamma(len(terms) + 1)) + _TINY))
    return out


def _point_dot(a: list, b: list, k: int) -> Affine:
    """``Σ_q a_q b_q`` of point arrays as a form without noise symbols (rounding in its error).

    The computed sum differs from the exact one by at most ``γ_{q+1} Σ |a_q b_q|``
    (Higham, Thm 3.1), which is the form's error radius, rounded up.
    """
    c = sum(x * y for x, y in zip(a, b, strict=True))
    mags = sum(np.abs(x * y) for x, y in zip(a, b, strict=True))
    e = round_up(gamma(len(a) + 1) * mags + _TINY)
    return Affine(c, np.zeros(c.shape + (k,)), e)


def _square_norm_bound(R: list) -> np.ndarray:
    """``σ²`` with ``A Aᵀ ⪯ σ² I`` for every ``A`` with ``|A_iq| ≤ R_iq`` (rounded up).

    ``λ_max(A Aᵀ) = ‖A‖₂² ≤ ‖R‖₂²`` (the spectral norm is monotone on
    non-negative matrices, and ``‖A‖₂ ≤ ‖ |A| ‖₂``). For ``n = 2`` that is the
    largest eigenvalue of ``R Rᵀ`` in closed form, ``(τ + √(τ² − 4δ²))/2``
    with ``τ = ‖R‖²_F`` and ``δ = det R = R₀₀ R₁₁`` (``R`` lower triangular;
    rounded so the value only grows: ``τ`` up, ``δ`` down, as it increases
    with ``τ`` and decreases with ``δ``), never above the Frobenius bound
    ``τ``, which is used otherwise.
    """
    n = len(R)
    terms = [round_up(R[i][q] * R[i][q]) for i in range(n) for q in range(n)
             if not (isinstance(R[i][q], float) and R[i][q] == 0.0)]
    tau = round_up(sum(terms) * (1 + gamma(len(terms) + 1)) + _TINY)
    if n != 2 or not (isinstance(R[0][1], float) and R[0][1] == 0.0):
        return tau
    det_lo = round_down(R[0][0] * R[1][1])            # R lower triangular: det R = R₀₀ R₁₁
    disc = np.maximum(round_up(round_up(tau * tau) - round_down(4.0 * round_down(det_lo * det_lo))),
                      0.0)
    lam = round_up(0.5 * round_up(tau + round_up(np.sqrt(disc))))
    return np.minimum(lam, tau)


def _total(forms: list) -> Affine:
    """Sum of a non-empty list of forms."""
    acc = forms[0]
    for f in forms[1:]:
        acc = acc + f
    return acc


def _errors_to_symbols(h: Affine) -> Affine:
    """Move the error of each entry of ``h`` onto a noise symbol of its own.

    Those symbols are ``h``'s last ``width`` columns, zero so far (:func:`_linear`'s
    ``extra``); entry ``j``'s error becomes the coefficient of column ``j`` of them.
    """
    width, G = h.c.shape[1], h.G
    G[:, np.arange(width), G.shape[-1] - width + np.arange(width)] = h.e
    return Affine(h.c, G, np.zeros_like(h.e))


def _expand(v, cols, k: int):
    """A form on the noise symbols ``cols`` (its columns, in that order) as one on all ``k``.

    The coefficients are the same numbers in other places, so the cached
    radius (an upper bound of their absolute sum) holds as it is.
    """
    if not isinstance(v, Affine):
        return v
    G = np.zeros(v.G.shape[:-1] + (k,))
    G[..., cols] = v.G
    return Affine(v.c, G, v.e, v._radius)


def _linear(h: Affine, W: np.ndarray, b: np.ndarray, extra: int = 0) -> Affine:
    """``W h + b`` on a batch of affine vectors, with rounding bounded (module docstring).

    ``extra`` zero columns (noise symbols not used yet) are appended to the coefficients.
    """
    absW = np.abs(W)
    width = W.shape[1]
    c = h.c @ W.T + b
    N, k = h.G.shape[0], h.G.shape[-1]
    G = np.zeros((N, W.shape[0], k + extra)) if extra else np.empty((N, W.shape[0], k))
    np.matmul(W, h.G, out=G[..., :k])
    g = gamma(width + 1)
    mags = np.abs(h.c) @ absW.T + np.abs(b) + np.sum(np.abs(h.G), axis=2) @ absW.T
    e = round_up((h.e @ absW.T) * (1 + g) + g * mags + width * 1e-300)
    return Affine(c, G, e)
