"""Interval arithmetic with outward rounding, batched over boxes, and an evaluator of CasADi graphs.

An :class:`Interval` holds two arrays ``lo`` and ``hi`` of the same shape; the
first axis is usually the batch of boxes. Every operation returns an interval
that contains the exact (real-number) result for every choice of the operands
inside their intervals. This is what makes :mod:`ccm_casadi.verify` sound.

Why the bounds are sound
------------------------
1. IEEE-754 double arithmetic rounds ``+ − × ÷ √`` to nearest, so the error of
   one operation is at most half a unit in the last place (ulp). Each lower
   bound is moved down and each upper bound up by at least one ulp after
   every such operation (:func:`round_down`, :func:`round_up`), which more
   than covers it.
2. ``exp``, ``log``, ``tanh`` and the other monotone functions are evaluated
   at the end points and widened by :data:`TRANSCENDENTAL_ULPS` ulps (plus
   the smallest subnormal). NumPy's and glibc's float64 kernels of these
   functions are documented to be accurate to a few ulps; the margin is 16.
   Their known ranges are enforced as well (``tanh`` stays in ``[−1, 1]``,
   ``exp`` is positive).
3. A product of a point matrix with an interval vector or matrix
   (:func:`point_matmul`) is computed in midpoint–radius form. The rounding
   error of a dot product of length ``k`` is bounded by
   ``γ_k Σ |terms|`` with ``γ_k = k u / (1 − k u)`` and ``u = 2⁻⁵³``
   (Higham, *Accuracy and Stability of Numerical Algorithms*, Thm 3.1); this
   bound holds for every order of summation and with or without fused
   multiply–add, so BLAS may compute the products as it likes.
4. Anything that is not finite (an overflow, a division by an interval that
   contains zero, a logarithm of a non-positive number) becomes an interval
   with an infinite end, ``[−inf, inf]`` or NaN, which :mod:`ccm_casadi.verify`
   treats as "not proved", never as a proof. An overflow keeps its near end
   finite (the largest double, :func:`round_down`), so that a later operation
   such as ``1/x`` still encloses the exact value.

The same operations exist for affine forms in :mod:`ccm_casadi.affine`, and
:mod:`ccm_casadi.graph` applies either kind to a CasADi graph.
"""

from __future__ import annotations

from dataclasses import dataclass
from decimal import ROUND_CEILING, ROUND_FLOOR, Decimal, localcontext

import numpy as np

from .errors import VerificationError

__all__ = ["Interval", "point_matmul", "interval_matmul", "TRANSCENDENTAL_ULPS", "gamma",
           "round_down", "round_up", "up_sum", "lower_text", "upper_text"]

TRANSCENDENTAL_ULPS = 16
_EPS = np.finfo(float).eps          # 2⁻⁵², one ulp at 1
_U = _EPS / 2                       # unit roundoff
_TINY = np.finfo(float).smallest_subnormal


def gamma(k: int) -> float:
    """Higham's ``γ_k = k u / (1 − k u)``, rounded up, for a dot product of length ``k``.

    Parameters
    ----------
    k : int
        Number of terms.

    Returns
    -------
    float
    """
    return float(np.nextafter(k * _U / (1 - k * _U), np.inf)) * (1 + 4 * _EPS)


_MAX = np.finfo(float).max


def lower_text(value, digits: int = 4) -> str:
    """A lower bound written with ``digits`` decimals, rounded down (never above it).

    Rounding a proved bound to the nearest decimal can print a figure the proof
    does not reach (0.05099 as 0.0510); the decimal is taken from the float's
    exact value (:class:`decimal.Decimal`), so the text is at most the bound.

    Parameters
    ----------
    value : float
        The bound (``±inf`` and NaN are written as they are).
    digits : int
        Decimals.

    Returns
    -------
    str
        E.g. ``lower_text(0.050986) == "0.0509"``, ``lower_text(-0.99152) == "-0.9916"``.
    """
    return _directed_text(value, digits, ROUND_FLOOR)


def upper_text(value, digits: int = 4) -> str:
    """An upper bound written with ``digits`` decimals, rounded up (never below it).

    The mirror of :func:`lower_text`, for a sampled worst rate (the minimum is
    at most that) and its gap to a proved bound (the width of the interval that
    holds the true minimum): no text understates them.

    Parameters
    ----------
    value : float
        The figure bounding from above; infinities and NaN are kept.
    digits : int
        How many decimals are written.

    Returns
    -------
    str
        At least ``value`` and less than one unit of its last decimal above it:
        ``upper_text(0.005014) == "0.0051"``, ``upper_text(-0.99152) == "-0.9915"``.
    """
    return _directed_text(value, digits, ROUND_CEILING)


def _directed_text(value, digits: int, rounding: str) -> str:
    """``value`` with ``digits`` decimals, its exact binary value rounded as ``rounding`` says."""
    value = float(value) + 0.0      # -0.0 is written as 0
    if not np.isfinite(value):
        return format(value, f".{digits}f")
    with localcontext() as ctx:
        ctx.prec = 400          # every float's exact value fits: quantize never signals
        text = str(Decimal(value).quantize(Decimal(1).scaleb(-digits), rounding=rounding))
    return "0." + "0" * digits if text == "-0." + "0" * digits else text  # -0.00001 rounded up


def _step(v):
    """``min(|v| ε + ν, max)`` (ε one ulp at 1, ν the smallest subnormal), and ``v``.

    For a finite ``v`` this is at least the spacing of the doubles next to
    ``v`` on either side: it is ``|v| ε`` exactly (a power of two times
    ``v``) or, where that is subnormal, rounded to nearest from a value above
    the spacing, which is a double; ``ν`` covers zero and the subnormals.
    """
    v = np.asarray(v, dtype=float)
    step = np.abs(v)
    if step.ndim == 0:
        return v, np.minimum(step * _EPS + _TINY, _MAX)
    step *= _EPS
    step += _TINY
    np.minimum(step, _MAX, out=step)
    return v, step


def _down(v):
    # +inf becomes the largest double: an exact value that rounded to +inf is at least that
    # large, and a later operation must not read +inf as a bound (1/[inf, inf] = [0, 0])
    v, step = _step(v)
    if step.ndim == 0:
        return np.minimum(v - step, _MAX)
    return np.minimum(np.subtract(v, step, out=step), _MAX, out=step)


def _up(v):
    v, step = _step(v)
    if step.ndim == 0:
        return np.maximum(v + step, -_MAX)
    return np.maximum(np.add(v, step, out=step), -_MAX, out=step)


def round_down(v):
    """``v`` moved towards −inf by one to two ulps (covers one rounding to nearest).

    ``v − min(|v| ε + ν, max)``: since that step is at least the spacing of
    the doubles below ``v`` (:func:`_step`) and rounding is monotone, the
    result is at most ``nextafter(v, −inf)``, at two to three times the speed.
    ``+inf`` becomes the largest finite double (``−inf`` its negative in
    :func:`round_up`): a result that overflowed to ``+inf`` has an exact value
    at least that large, while ``+inf`` as a lower bound would let a later
    operation turn it into a finite, wrong one (``1/[inf, inf] = [0, 0]`` where
    the exact value is ``1/x²`` of an ``x`` near 1e155, found by an audit).
    ``−inf`` stays ``−inf`` and NaN stays NaN: not finite, so never a proof.

    Parameters
    ----------
    v : array_like

    Returns
    -------
    ndarray
    """
    return _down(v)


def round_up(v):
    """``v`` moved towards +inf by one to two ulps (covers one rounding to nearest).

    ``v + min(|v| ε + ν, max)``, at least ``nextafter(v, +inf)`` (see
    :func:`round_down`).

    Parameters
    ----------
    v : array_like

    Returns
    -------
    ndarray
    """
    return _up(v)


def up_sum(a, axis):
    """An upper bound of the exact sum of non-negative terms along ``axis``.

    Parameters
    ----------
    a : ndarray
        Non-negative terms.
    axis : int or tuple of int
        Axes summed.

    Returns
    -------
    ndarray
    """
    a = np.asarray(a)
    k = a.size // max(1, np.sum(a, axis=axis).size)
    return _up(np.sum(a, axis=axis) * (1 + gamma(k)) + k * _TINY)


def _widen(lo, hi, ulps):
    """Widen by ``ulps`` relative ulps plus the smallest subnormal."""
    return (lo - (np.abs(lo) * (ulps * _EPS) + _TINY),
            hi + (np.abs(hi) * (ulps * _EPS) + _TINY))


@dataclass
class Interval:
    """A batch of closed intervals ``[lo, hi]`` (element-wise).

    Parameters
    ----------
    lo, hi : ndarray
        Lower and upper bounds, same shape.
    """

    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def point(cls, v):
        """The degenerate interval ``[v, v]``.

        Parameters
        ----------
        v : array_like
            Values.

        Returns
        -------
        Interval
        """
        v = np.asarray(v, dtype=float)
        return cls(v.copy(), v.copy())

    @property
    def shape(self):
        """Shape of the bound arrays."""
        return self.lo.shape

    def mid_rad(self):
        """Midpoint ``c`` and a radius ``ρ`` with ``[lo, hi] ⊆ [c − ρ, c + ρ]``.

        Returns
        -------
        c, rad : ndarray
        """
        c = 0.5 * self.lo + 0.5 * self.hi
        rad = _up(np.maximum(_up(self.hi - c), _up(c - self.lo)))
        return c, rad

    def mag(self) -> np.ndarray:
        """``max(|lo|, |hi|)``, the largest absolute value in the interval."""
        return np.maximum(np.abs(self.lo), np.abs(self.hi))

    def __getitem__(self, idx):
        return Interval(self.lo[idx], self.hi[idx])

    def __add__(self, other):
        o = _as_interval(other)
        return Interval(_down(self.lo + o.lo), _up(self.hi + o.hi))

    __radd__ = __add__

    def __sub__(self, other):
        o = _as_interval(other)
        return Interval(_down(self.lo - o.hi), _up(self.hi - o.lo))

    def __rsub__(self, other):
        return _as_interval(other) - self

    def __neg__(self):
        return Interval(-self.hi, -self.lo)

    def __mul__(self, other):
        o = _as_interval(other)
        p = (self.lo * o.lo, self.lo * o.hi, self.hi * o.lo, self.hi * o.hi)
        lo = np.minimum(np.minimum(p[0], p[1]), np.minimum(p[2], p[3]))
        hi = np.maximum(np.maximum(p[0], p[1]), np.maximum(p[2], p[3]))
        return Interval(_down(lo), _up(hi))

    __rmul__ = __mul__

    def __truediv__(self, other):
        return self * _as_interval(other).reciprocal()

    def reciprocal(self):
        """``1 / [lo, hi]``; ``[−inf, inf]`` where the interval contains zero."""
        bad = (self.lo <= 0) & (self.hi >= 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            lo, hi = _down(1.0 / self.hi), _up(1.0 / self.lo)
        return Interval(np.where(bad, -np.inf, lo), np.where(bad, np.inf, hi))

    def sq(self):
        """``[lo, hi]²`` (tight: zero is the minimum when the interval contains it)."""
        a, b = self.lo * self.lo, self.hi * self.hi
        zero = (self.lo <= 0) & (self.hi >= 0)
        lo = np.where(zero, 0.0, _down(np.minimum(a, b)))
        return Interval(lo, _up(np.maximum(a, b)))

    def monotone(self, fn, increasing=True, lower=-np.inf, upper=np.inf):
        """Image under a monotone function, widened for its rounding error.

        Parameters
        ----------
        fn : callable
            NumPy ufunc, monotone on the interval.
        increasing : bool
            Whether ``fn`` increases.
        lower, upper : float
            Known range of ``fn`` to clip the widened bounds to.

        Returns
        -------
        Interval
        """
        with np.errstate(all="ignore"):
            a = fn(self.lo)
            b = a if self.hi is self.lo else fn(self.hi)     # a point: one evaluation
        lo, hi = (a, b) if increasing else (b, a)
        lo, hi = _widen(lo, hi, TRANSCENDENTAL_ULPS)
        return Interval(np.maximum(lo, lower), np.minimum(hi, upper))

    def twice(self):
        """``2 [lo, hi]``: exact, but a bound that overflows is kept finite on its side.

        A lower bound whose double overflows to ``+inf`` (an exact value above
        the largest double) becomes the largest double, as in :func:`round_down`,
        and an upper bound that overflows to ``−inf`` its negative: otherwise a
        later operation would read ``+inf`` as a bound (``1/[inf, inf] = [0, 0]``).
        """
        with np.errstate(over="ignore"):
            return Interval(np.minimum(2.0 * self.lo, _MAX), np.maximum(2.0 * self.hi, -_MAX))

    def exp(self):
        """``exp`` of the interval."""
        return self.monotone(np.exp, lower=0.0)

    def log(self):
        """``log`` of the interval; NaN where it reaches zero or below."""
        return _log(self)

    def sqrt(self):
        """``sqrt`` of the interval; NaN where it reaches below zero."""
        return _sqrt(self)

    def tanh(self):
        """``tanh`` of the interval."""
        return self.monotone(np.tanh, lower=-1.0, upper=1.0)

    def fabs(self):
        """``|x|`` over the interval."""
        return _fabs(self)

    def fmin(self, other):
        """Element-wise minimum.

        Parameters
        ----------
        other : Interval or float
            Second operand.

        Returns
        -------
        Interval
        """
        o = _as_interval(other)
        return Interval(np.minimum(self.lo, o.lo), np.minimum(self.hi, o.hi))

    def fmax(self, other):
        """Element-wise maximum.

        Parameters
        ----------
        other : Interval or float
            Second operand.

        Returns
        -------
        Interval
        """
        o = _as_interval(other)
        return Interval(np.maximum(self.lo, o.lo), np.maximum(self.hi, o.hi))

    def intersect(self, other):
        """Intersection (may be empty: ``lo > hi``).

        Parameters
        ----------
        other : Interval
            Second operand.

        Returns
        -------
        Interval
        """
        return Interval(np.maximum(self.lo, other.lo), np.minimum(self.hi, other.hi))


def _as_interval(v) -> Interval:
    return v if isinstance(v, Interval) else Interval.point(v)


def _round_up_radius(rad, mid_abs, k):
    """Radius of a computed dot product of length ``k`` (see module docstring, item 3)."""
    g = gamma(k + 2)
    return _up((rad + g * mid_abs) * (1 + g) + k * _TINY)


def point_matmul(P: np.ndarray, x: Interval, right: np.ndarray | None = None) -> Interval:
    """Enclosure of ``P @ x`` (and of ``P @ x @ right`` if ``right`` is given).

    Parameters
    ----------
    P : ndarray, shape (..., p, q)
        Point matrices (broadcast over the batch).
    x : Interval, shape (..., q, r)
        Interval matrices.
    right : ndarray, shape (..., r, s), optional
        Point matrices multiplied on the right.

    Returns
    -------
    Interval
        Contains ``P X (right)`` for every ``X`` in ``x``.
    """
    c, rad = x.mid_rad()
    mid = P @ c
    radius = _round_up_radius(np.abs(P) @ rad, np.abs(P) @ np.abs(c), P.shape[-1])
    out = Interval(_down(mid - radius), _up(mid + radius))
    if right is None:
        return out
    c, rad = out.mid_rad()
    mid = c @ right
    radius = _round_up_radius(rad @ np.abs(right), np.abs(c) @ np.abs(right), right.shape[-2])
    return Interval(_down(mid - radius), _up(mid + radius))


def interval_matmul(a: Interval, b: Interval) -> Interval:
    """Enclosure of ``A @ B`` for interval matrices (midpoint–radius, Rump's product).

    Parameters
    ----------
    a : Interval, shape (..., p, q)
    b : Interval, shape (..., q, r)

    Returns
    -------
    Interval
        Contains ``A B`` for every ``A`` in ``a`` and ``B`` in ``b``.
    """
    ac, ar = a.mid_rad()
    bc, br = b.mid_rad()
    mid = ac @ bc
    spread = np.abs(ac) @ br + ar @ (np.abs(bc) + br)
    radius = _round_up_radius(spread, np.abs(ac) @ np.abs(bc), a.shape[-1])
    return Interval(_down(mid - radius), _up(mid + radius))


def _const_exponent(b) -> int:
    """The integer exponent of a CasADi ``pow``/``constpow`` node (it must be constant)."""
    lo, hi = (b.lo, b.hi) if isinstance(b, Interval) else (b.c, b.c)
    e = np.unique(np.concatenate([np.ravel(lo), np.ravel(hi)]))
    radius = 0.0 if isinstance(b, Interval) else float(np.max(b.radius(), initial=0.0))
    if e.size != 1 or radius != 0.0 or e[0] != np.round(e[0]):
        raise VerificationError("pow with a non-constant or non-integer exponent is not "
                                "supported by the verifier")
    return int(e[0])


def _int_pow(a, b):
    """``a ** k`` for a constant integer ``k`` by repeated products (squares where even)."""
    k = _const_exponent(b)
    base = a if k >= 0 else a.reciprocal()
    k = abs(k)
    if k == 0:
        return base * 0.0 + 1.0
    out = None
    while k:
        if k % 2:
            out = base if out is None else out * base
        k //= 2
        if k:
            base = base.sq()
    return out


def _log(a):
    out = a.monotone(np.log)
    bad = a.lo <= 0
    return Interval(np.where(bad, np.nan, out.lo), np.where(bad, np.nan, out.hi))


def _sqrt(a):
    out = Interval(_down(np.sqrt(np.maximum(a.lo, 0.0))), _up(np.sqrt(np.maximum(a.hi, 0.0))))
    bad = a.lo < 0
    return Interval(np.where(bad, np.nan, np.maximum(out.lo, 0.0)), np.where(bad, np.nan, out.hi))


def _fabs(a):
    zero = (a.lo <= 0) & (a.hi >= 0)
    lo = np.where(zero, 0.0, np.minimum(np.abs(a.lo), np.abs(a.hi)))
    return Interval(lo, a.mag())
