"""Affine arithmetic with rigorous rounding, batched over boxes.

An affine form ``x̂ = c + Σ_i G_i ε_i + e η`` stands for every value it can
take as the noise symbols ``ε_i`` range over ``[−1, 1]`` and ``η`` over
``[−1, 1]``; ``e ≥ 0`` collects everything that is not linear in the
``ε_i`` (approximation errors of nonlinear operations and rounding errors).
A box ``[lo, hi]`` of the verifier's variables becomes one noise symbol per
coordinate, so quantities computed from the same coordinates keep their
correlation (interval arithmetic loses it: through a three-layer ``tanh``
network it overestimates a metric entry fifty-fold on a box of width 0.06,
where affine forms are within a few per cent).

Why the bounds are sound
------------------------
* Linear operations (``+``, ``−``, scaling) are exact in real arithmetic; the
  rounding error of each computed coefficient is at most ``u`` times its
  magnitude (``u = 2⁻⁵³``), and ``8 u`` times the magnitudes of all terms is
  added to ``e`` (rounded up), which covers up to eight roundings per entry.
  A sum rounds each coefficient once, with an error of at most ``u`` of the
  *computed* value (Higham (2.5)), so there the magnitudes are the result's,
  and the same pass bounds its radius. In a product the coefficients
  ``c G'_i + c' G_i`` are bounded in magnitude by ``|c| R' + |c'| R``.
* A product ``x̂ ŷ`` is ``c_x c_y + c_x Gy ε + c_y Gx ε`` plus a remainder
  whose magnitude is at most ``|c_x| e_y + |c_y| e_x + R_x R_y`` with
  ``R = Σ |G_i| + e`` the total radius. Of the quadratic part, the squares
  ``Σ_i Gx_i Gy_i ε_i²`` lie in ``½ s ± ½ Σ_i |Gx_i Gy_i|`` (``s = Σ_i Gx_i
  Gy_i``, as ``ε_i² ∈ [0, 1]``) and the rest is at most ``R_x R_y −
  Σ_i |Gx_i Gy_i|``: so ``½ s`` moves to the centre and ``½ Σ_i |Gx_i Gy_i|``
  comes off the remainder (the rounding of both sums, ``γ_{k+1}`` of
  ``Σ_i |Gx_i Gy_i|``, goes on it).
* A square is ``c² + 2 c G ε`` plus ``(G ε + e η)² ∈ [0, R²]`` plus
  ``2 |c| e``, so the centre moves by ``R²/2`` and ``e`` grows by ``R²/2``.
* A nonlinear function ``f`` is linearised on the interval hull
  ``[lo, hi] = c ∓ R`` of its argument with the secant slope ``α`` (a double;
  any value would be sound, the secant makes the error small). The remainder
  ``g(t) = f(t) − α t`` is smooth, so its extrema on ``[lo, hi]`` lie at the
  end points or where ``f′(t) = α``. Those critical points have closed forms
  (``±atanh √(1 − α)`` for ``tanh``, ``log α`` for ``exp``, ``1/α`` for
  ``log``, ``1/(4α²)`` for ``sqrt``, ``±√(−1/α)`` for ``1/t``), which are
  enclosed with interval arithmetic; ``g`` is bounded with interval
  arithmetic (:mod:`ccm_casadi.interval`, widened for each function's rounding
  error) at both end points and on each critical enclosure inside the hull.
  The hull of these bounds is ``ζ ± δ``, and ``f(x̂) = α x̂ + ζ ± δ``.
* Operations without an affine rule (``|t|``, ``min``, ``max``) bound the
  result with interval arithmetic and keep it as a centre plus an error.
* A non-finite value anywhere (overflow, division by an interval containing
  zero, a logarithm of a non-positive number) makes the form NaN, which the
  verifier counts as "not proved".
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .interval import Interval, gamma, round_down, round_up

__all__ = ["Affine"]

_U = np.finfo(float).eps / 2
_TINY = np.finfo(float).smallest_subnormal


@dataclass
class Affine:
    """A batch of affine forms ``c + G ε + e η``.

    Parameters
    ----------
    c : ndarray, shape (N, ...)
        Centres.
    G : ndarray, shape (N, ..., k)
        Coefficients of the ``k`` noise symbols.
    e : ndarray, shape (N, ...)
        Non-negative error radii.
    _radius : ndarray, optional
        Cache of :meth:`radius` (filled on first use, or by an operation that
        bounds it without a pass over ``G``; never passed by callers).
    """

    c: np.ndarray
    G: np.ndarray
    e: np.ndarray
    _radius: np.ndarray | None = field(default=None, repr=False, compare=False)

    @classmethod
    def from_box(cls, lo, hi, slots, k: int):
        """One form per coordinate of a batch of boxes, each on its own noise symbol.

        Parameters
        ----------
        lo, hi : ndarray, shape (N, d)
            The boxes.
        slots : sequence of int
            Noise symbol of each of the ``d`` coordinates.
        k : int
            Total number of noise symbols.

        Returns
        -------
        list of Affine
            ``d`` scalar forms (shape ``(N,)`` each).
        """
        iv = Interval(np.asarray(lo, float), np.asarray(hi, float))
        c, rad = iv.mid_rad()
        out = []
        for j, s in enumerate(slots):
            G = np.zeros((c.shape[0], k))
            G[:, s] = rad[:, j]
            out.append(cls(c[:, j].copy(), G, np.zeros(c.shape[0])))
        return out

    @classmethod
    def from_interval(cls, iv: Interval, k: int):
        """An interval as a form with no noise symbols (centre plus error).

        Parameters
        ----------
        iv : Interval
            Bounds.
        k : int
            Number of noise symbols.

        Returns
        -------
        Affine
        """
        c, rad = iv.mid_rad()
        return cls(c, np.zeros(c.shape + (k,)), rad)

    @property
    def k(self) -> int:
        """Number of noise symbols."""
        return self.G.shape[-1]

    def __getitem__(self, idx):
        """The forms of the batch entries ``idx`` (like :class:`Interval`'s indexing)."""
        return Affine(self.c[idx], self.G[idx], self.e[idx])

    def radius(self) -> np.ndarray:
        """Total radius: an upper bound of ``Σ |G_i| + e`` (computed once per form)."""
        if self._radius is None:
            self._radius = _sum_up(np.abs(self.G), self.e)
        return self._radius

    def interval(self) -> Interval:
        """The interval hull ``[c − R, c + R]`` of the form."""
        R = self.radius()
        return Interval(round_down(self.c - R), round_up(self.c + R))

    def _rounded(self, c, G, e, scale):
        """A form with ``8 u · scale`` added to its error (``scale`` ≥ magnitudes of terms).

        ``8 u`` covers the relative rounding errors; a result that underflows
        (below ``2⁻¹⁰²²``) has an absolute error of up to ``ν/2`` instead (``ν``
        the smallest subnormal), once per rounded product, and a form rounds at
        most three per coefficient and ``k/2 + 2`` in its centre, so
        ``4 (k + 1) ν`` covers them (a single ``ν`` did not, found by an audit:
        ``k = 200`` coefficients of ``2⁻⁶⁰⁰`` scaled by ``0.49 · 2⁻⁴⁷⁴``).
        """
        tiny = 4.0 * (G.shape[-1] + 1) * _TINY
        e = round_up(e + round_up(8 * _U * scale) + tiny)
        return Affine(c, G, e)

    # ---- linear operations -------------------------------------------------
    def __add__(self, other):
        o = _lift(other, self)
        c, G = self.c + o.c, self.G + o.G
        # one rounding per sum, at most u of the computed value (Higham (2.5)), so u of the
        # result's magnitudes covers it: the pass that bounds them gives the radius as well
        absG = _sum(np.abs(G))
        out = self._rounded(c, G, round_up(self.e + o.e), np.abs(c) + absG)
        out._radius = _radius_up(absG, out.e, G.shape[-1])
        return out

    __radd__ = __add__

    def __neg__(self):
        return Affine(-self.c, -self.G, self.e)

    def __sub__(self, other):
        return self + (-_lift(other, self))

    def __rsub__(self, other):
        return _lift(other, self) + (-self)

    def twice(self):
        """``2 x̂``: exact, or NaN where a centre, coefficient or error overflows."""
        with np.errstate(over="ignore"):
            c, G, e = 2.0 * self.c, 2.0 * self.G, 2.0 * self.e
        if not (np.isfinite(c).all() and np.isfinite(e).all() and np.isfinite(G).all()):
            finite = np.isfinite(c) & np.isfinite(e) & np.isfinite(G).all(axis=-1)
            c = np.where(finite, c, np.nan)  # not proved (the module docstring)
        return Affine(c, G, e)

    def scale(self, s):
        """``s x̂`` for point values ``s`` (broadcast to the centres).

        Parameters
        ----------
        s : float or ndarray
            Factors.

        Returns
        -------
        Affine
        """
        s = np.asarray(s, float)
        c, G = s * self.c, (s * self.G if s.ndim == 0 else s[..., None] * self.G)
        # Σ |fl(s G_i)| ≤ (1 + u) |s| Σ |G_i| ≤ (1 + u) |s| R with R ≥ Σ |G_i| the (cached)
        # radius; the factor (1 + 4u) also covers rounding |s| R itself
        scale = np.abs(c) + np.abs(s) * self.radius() * (1 + 4 * _U)
        return self._rounded(c, G, round_up(np.abs(s) * self.e), scale)

    def shift(self, s: float):
        """``x̂ + s`` for a constant ``s``.

        Parameters
        ----------
        s : float
            The constant.

        Returns
        -------
        Affine
        """
        c = self.c + s
        return self._rounded(c, self.G, self.e, np.abs(c))

    # ---- products ----------------------------------------------------------
    def __mul__(self, other):
        if isinstance(other, (int, float)):
            return self.scale(float(other))
        o = _lift(other, self)
        prod = self.G * o.G
        s = _sum(prod)
        s_abs = _sum(np.abs(prod, out=prod))
        g = gamma(self.k + 1)
        c = self.c * o.c + 0.5 * s
        G = self.c[..., None] * o.G
        G += o.c[..., None] * self.G
        Ra, Rb = self.radius(), o.radius()
        terms = np.abs(self.c) * o.e + np.abs(o.c) * self.e + Ra * Rb
        # the squares' half (½ Σ G_i G'_i) is in the centre, so ½ Σ |G_i G'_i| comes off the
        # remainder (at least; rounded down) and the rounding of Σ G_i G'_i (γ of Σ |G_i G'_i|,
        # taken twice) goes on it
        e = round_up(terms - round_down(0.5 * s_abs * (1 - 2 * g)) + g * s_abs)
        # Σ |c G'_i| + |c' G_i| ≤ |c| R' + |c'| R (the radii bound Σ |G_i|), and (1 + 4u)
        # covers rounding those two products and their sum
        scale = np.abs(c) + 0.5 * s_abs + (np.abs(self.c) * Rb + np.abs(o.c) * Ra) * (1 + 4 * _U)
        return self._rounded(c, G, np.maximum(e, 0.0), scale + terms + g * s_abs)

    __rmul__ = __mul__

    def sq(self):
        """``x̂²`` (the quadratic remainder is non-negative, so the centre moves up)."""
        R = self.radius()
        half = round_up(0.5 * R * R)
        c = self.c * self.c + half
        G = 2.0 * self.c[..., None] * self.G
        e = round_up(2.0 * np.abs(self.c) * self.e + half)
        return self._rounded(c, G, e, np.abs(c) + _sum(np.abs(G)) + half)

    def __truediv__(self, other):
        return self * _lift(other, self).reciprocal()

    def __rtruediv__(self, other):
        return _lift(other, self) * self.reciprocal()

    # ---- nonlinear functions (secant linearisation) ------------------------
    def _linearise(self, fn, slope, critical):
        """``f(x̂) = α x̂ + ζ ± δ`` with ``α`` the secant slope of ``f`` on the hull.

        ``ζ ± δ`` encloses ``g(t) = f(t) − α t`` on the hull ``[lo, hi]``: its
        extrema lie at the end points or where ``f′(t) = α``; ``critical(α)``
        returns rigorous enclosures of those points, and ``g`` is bounded on
        each (intersected with the hull) by interval arithmetic.
        """
        box = self.interval()
        return self._linearise_at(box, *_ends(box, fn), fn, slope, critical)

    def _linearise_at(self, box, f_lo, f_hi, fn, slope, critical):
        """:meth:`_linearise` given the hull ``box`` and ``fn``'s bounds at its end points."""
        lo, hi, box_radius = box.lo, box.hi, self.radius()
        with np.errstate(all="ignore"):
            width = hi - lo
            alpha = np.where(width > 0, (f_hi.hi - f_lo.lo) / np.where(width > 0, width, 1.0),
                             0.0)
        alpha = np.where(np.isfinite(alpha), alpha, 0.0) if slope is None else slope(alpha)
        a = Interval.point(alpha)

        def g(t: Interval) -> Interval:
            return fn(t) - a * t

        parts = [f_lo - a * Interval.point(lo), f_hi - a * Interval.point(hi)]
        for t in critical(a):
            t = Interval(np.maximum(t.lo, lo), np.minimum(t.hi, hi))
            inside = t.lo <= t.hi
            t = Interval(np.where(inside, t.lo, lo), np.where(inside, t.hi, lo))
            parts.append(g(t))
        hull = Interval(np.minimum.reduce([p.lo for p in parts]),
                        np.maximum.reduce([p.hi for p in parts]))
        zeta, delta = hull.mid_rad()
        out = self.scale(alpha)
        out = Affine(out.c + zeta, out.G, round_up(out.e + delta))
        out = out._rounded(out.c, out.G, out.e, np.abs(out.c))
        # its radius without another pass over the generators: Σ |fl(α G_i)| ≤ (1 + u) |α| R
        # (R ≥ Σ |G_i| this form's radius), and (1 + 4u) covers rounding |α| R too; an upper
        # bound of Σ |G_i| + e is all any use of the radius needs
        out._radius = round_up(round_up(np.abs(alpha) * box_radius * (1 + 4 * _U)) + out.e)
        return out

    def tanh(self):
        """``tanh(x̂)``: critical points ``±atanh(√(1 − α))``."""
        def critical(a):
            root = (1.0 - a).sqrt()
            root = Interval(np.minimum(root.lo, 1.0), np.minimum(root.hi, 1.0))
            t = root.monotone(np.arctanh)
            return [t, -t]
        # tanh increases, so its bound on the hull is [bound at lo, bound at hi]
        box = self.interval()
        f_lo, f_hi = _ends(box, Interval.tanh)
        with np.errstate(all="ignore"):
            form = self._linearise_at(box, f_lo, f_hi, Interval.tanh, None, critical)
            return self._narrower(form, Interval(f_lo.lo, f_hi.hi))

    def _narrower(self, form, iv: Interval):
        """Per entry, ``form`` or the interval bound ``iv`` of ``f`` on the hull, the narrower.

        On wide boxes a linearisation can be far wider than the function's range
        (``tanh`` is in ``[−1, 1]``); both are sound. The form keeps correlations, so it is
        kept unless it is more than twice as wide.
        """
        c, rad = iv.mid_rad()
        use_iv = ~(form.radius() <= 2.0 * rad)
        if not np.any(use_iv):
            return form
        return Affine(np.where(use_iv, c, form.c), np.where(use_iv[..., None], 0.0, form.G),
                      np.where(use_iv, rad, form.e))

    def exp(self):
        """``exp(x̂)``: critical point ``log α``."""
        with np.errstate(all="ignore"):
            return self._linearise(Interval.exp, None, lambda a: [a.log()])

    def log(self):
        """``log(x̂)``: critical point ``1/α``; NaN where the hull reaches zero or below."""
        with np.errstate(all="ignore"):
            out = self._linearise(Interval.log, None, lambda a: [a.reciprocal()])
        return _nan_where(out, self.interval().lo <= 0)

    def sqrt(self):
        """``sqrt(x̂)``: critical point ``1/(4α²)``; NaN where the hull reaches below zero."""
        with np.errstate(all="ignore"):
            out = self._linearise(Interval.sqrt, None,
                                  lambda a: [(a.sq() * 4.0).reciprocal()])
        return _nan_where(out, self.interval().lo < 0)

    def reciprocal(self):
        """``1 / x̂``: critical points ``±√(−1/α)``; NaN where the hull contains zero."""
        box = self.interval()
        bad = ~((box.lo > 0) | (box.hi < 0))

        def critical(a):
            t = (-a).reciprocal().sqrt()
            return [t, -t]
        with np.errstate(all="ignore"):
            return _nan_where(self._linearise(Interval.reciprocal, None, critical), bad)

    def _via_interval(self, fn):
        return Affine.from_interval(fn(self.interval()), self.k)

    def fabs(self):
        """``|x̂|`` (interval bound)."""
        return self._via_interval(Interval.fabs)

    def fmin(self, other):
        """Element-wise minimum (interval bound).

        Parameters
        ----------
        other : Affine, Interval or float
            Second operand.

        Returns
        -------
        Affine
        """
        return Affine.from_interval(self.interval().fmin(_lift(other, self).interval()), self.k)

    def fmax(self, other):
        """Element-wise maximum (interval bound).

        Parameters
        ----------
        other : Affine, Interval or float
            Second operand.

        Returns
        -------
        Affine
        """
        return Affine.from_interval(self.interval().fmax(_lift(other, self).interval()), self.k)


def _sum(a):
    return np.sum(a, axis=-1)


def _ends(box: Interval, fn):
    """``fn`` at the end points of ``box``, each a point interval evaluated once."""
    with np.errstate(all="ignore"):
        return fn(Interval(box.lo, box.lo)), fn(Interval(box.hi, box.hi))


def _sum_up(absG, e):
    return _radius_up(np.sum(absG, axis=-1), e, absG.shape[-1])


def _radius_up(total, e, k: int):
    """An upper bound of ``Σ |G_i| + e`` from the computed sum ``total`` of ``k`` terms."""
    return round_up((total + e) * (1 + (k + 2) * 2 * _U) + (k + 1) * _TINY)


def _lift(v, like: Affine) -> Affine:
    """A float, an Interval or an Affine as an Affine with ``like``'s noise symbols."""
    if isinstance(v, Affine):
        return v
    if isinstance(v, Interval):
        iv = v
    else:
        iv = Interval.point(v)
    shape = np.broadcast_shapes(iv.lo.shape, like.c.shape)
    iv = Interval(np.broadcast_to(iv.lo, shape), np.broadcast_to(iv.hi, shape))
    return Affine.from_interval(iv, like.k)


def _nan_where(a: Affine, bad) -> Affine:
    if not np.any(bad):
        return a
    return Affine(np.where(bad, np.nan, a.c), np.where(bad[..., None], np.nan, a.G),
                  np.where(bad, np.nan, a.e))
