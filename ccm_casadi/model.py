"""Plant models ``x+ = f(r, x) + g(r, x) u`` written once in CasADi symbols.

A user describes a plant by a Python function ``dynamics(x, r) -> (f, g)`` of
CasADi symbols and the boxes of state, input and uncertain parameter. Every
Jacobian the package needs (``A = ∂x+/∂x``, ``B = ∂x+/∂u``) is CasADi's exact
one; nothing is differentiated by hand or by finite differences.
"""

from __future__ import annotations

import hashlib
import importlib.util
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import casadi as ca
import numpy as np

from .errors import ModelError

__all__ = ["Model", "box_points", "load_model"]


def _as_box(box, name: str) -> np.ndarray:
    arr = np.asarray(box, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 1:
        raise ModelError(f"{name} must be a list of [low, high] pairs, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(arr[:, 0] >= arr[:, 1]):
        raise ModelError(f"{name} must have finite bounds with low < high, got {arr.tolist()}")
    return arr


@dataclass(frozen=True)
class Model:
    """A discrete-time control-affine plant with a boxed uncertain parameter.

    Parameters
    ----------
    dynamics : callable
        ``dynamics(x, r) -> (f, g)`` with ``x`` an ``n``-vector and ``r`` an
        ``l``-vector of CasADi ``SX`` symbols; ``f`` is ``n x 1`` and ``g`` is
        ``n x m`` so that ``x+ = f + g u``.
    state_box : array_like, shape (n, 2)
        Lower and upper bound of each state (the set 𝒳).
    input_box : array_like, shape (m, 2)
        Lower and upper bound of each input (the set 𝒰).
    parameter_box : array_like, shape (l, 2)
        Lower and upper bound of each uncertain parameter (the box ℛ).
    dt : float
        Sampling time of the discretisation, in ``time_unit``.
    name : str
        Short name of the plant.
    state_names, input_names, parameter_names : list of str, optional
        Labels used in reports; default ``x1, x2, …``, ``u1, …``, ``r1, …``.
    time_unit : str
        Unit of ``dt`` for reports.
    source_hash : str
        Hash of the model's source; part of the key of a saved metric.
    """

    dynamics: Callable
    state_box: np.ndarray
    input_box: np.ndarray
    parameter_box: np.ndarray
    dt: float
    name: str = "plant"
    state_names: list = field(default_factory=list)
    input_names: list = field(default_factory=list)
    parameter_names: list = field(default_factory=list)
    time_unit: str = "s"
    source_hash: str = ""

    def __post_init__(self):
        put = object.__setattr__
        put(self, "state_box", _as_box(self.state_box, "state_box"))
        put(self, "input_box", _as_box(self.input_box, "input_box"))
        put(self, "parameter_box", _as_box(self.parameter_box, "parameter_box"))
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ModelError(f"dt must be a positive number, got {self.dt}")
        n, m, l = self.n, self.m, self.l
        for attr, count, stem in (("state_names", n, "x"), ("input_names", m, "u"),
                                  ("parameter_names", l, "r")):
            names = list(getattr(self, attr)) or [f"{stem}{i + 1}" for i in range(count)]
            if len(names) != count:
                raise ModelError(f"{attr} has {len(names)} entries, expected {count}")
            put(self, attr, names)
        x, u, r = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("r", l)
        try:
            f, g = self.dynamics(x, r)
            f, g = ca.SX(f), ca.SX(g)
        except Exception as exc:  # the user's function failed on symbols
            raise ModelError(f"model {self.name!r}: dynamics(x, r) failed: {exc}") from exc
        if f.shape != (n, 1):
            raise ModelError(f"model {self.name!r}: f has shape {f.shape}, expected ({n}, 1)")
        if g.shape != (n, m):
            raise ModelError(f"model {self.name!r}: g has shape {g.shape}, expected ({n}, {m})")
        x_next = f + ca.mtimes(g, u)
        put(self, "_fg", ca.Function("fg", [x, r], [f, g], ["x", "r"], ["f", "g"]))
        put(self, "_step", ca.Function("step", [x, u, r], [x_next], ["x", "u", "r"], ["x_next"]))
        put(self, "_linear", ca.Function(
            "linearisation", [x, u, r],
            [x_next, ca.jacobian(x_next, x), ca.jacobian(x_next, u)],
            ["x", "u", "r"], ["x_next", "A", "B"]))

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
        """Number of uncertain parameters (ℓ in the paper)."""
        return self.parameter_box.shape[0]

    @property
    def step(self) -> ca.Function:
        """CasADi Function ``(x, u, r) -> x+``."""
        return self._step

    @property
    def linearisation(self) -> ca.Function:
        """CasADi Function ``(x, u, r) -> (x+, A, B)`` with exact Jacobians."""
        return self._linear

    def affine_in_parameter(self, include_successor: bool = False) -> bool:
        """Whether ``A`` and ``B`` are affine in ``r`` (their Hessian in ``r`` is zero).

        Checked symbolically (and, where the structure is not zero, numerically on
        random points of the boxes); when true, a condition that is convex in
        ``(A, B)`` holds on the whole parameter box once it holds at the box's
        vertices.

        Parameters
        ----------
        include_successor : bool
            Also require the successor ``x+`` to be affine in ``r``.

        Returns
        -------
        bool
        """
        x, u, r = ca.SX.sym("x", self.n), ca.SX.sym("u", self.m), ca.SX.sym("r", self.l)
        x_next, A, B = self._linear(x, u, r)
        parts = [A, B, x_next] if include_successor else [A, B]
        expr = ca.vertcat(*[ca.vec(p) for p in parts])
        second = ca.jacobian(ca.jacobian(expr, r), r)
        return second.nnz() == 0 or _zero_everywhere(second, (x, u, r), self)

    def check_finite(self, X, U, R, where: str = "", chunk: int = 100_000) -> None:
        """Refuse dynamics that are not finite at some point of a grid.

        ``f``, ``g``, ``A = ∂x+/∂x`` and ``B = ∂x+/∂u`` are evaluated at every
        row of ``(X, U, R)``; a NaN or an infinity in any of them is an error
        naming the first such point (in row order).

        Parameters
        ----------
        X : array_like, shape (N, n)
            States.
        U : array_like, shape (N, m)
            Inputs.
        R : array_like, shape (N, l)
            Parameter values.
        where : str
            Name of the grid, for the message (e.g. ``"the training grid"``).
        chunk : int
            Points evaluated at once, to bound memory.

        Raises
        ------
        ModelError
            If any of ``f``, ``g``, ``A``, ``B`` is not finite at a point.
        """
        X, U, R = (np.atleast_2d(np.asarray(v, dtype=float)) for v in (X, U, R))
        n, m = self.n, self.m
        for s in range(0, X.shape[0], chunk):
            Xs, Us, Rs = X[s:s + chunk], U[s:s + chunk], R[s:s + chunk]
            N = Xs.shape[0]
            f, g = self._fg.map(N)(Xs.T, Rs.T)
            _, A, B = self._linear.map(N)(Xs.T, Us.T, Rs.T)
            # map stacks matrix outputs horizontally: (rows, cols*N) -> (N, rows*cols)
            parts = {"f": np.array(f).T,
                     "g": np.array(g).reshape(n, N, m).transpose(1, 0, 2).reshape(N, -1),
                     "A = ∂x+/∂x": np.array(A).reshape(n, N, n).transpose(1, 0, 2).reshape(N, -1),
                     "B = ∂x+/∂u": np.array(B).reshape(n, N, m).transpose(1, 0, 2).reshape(N, -1)}
            bad = {name: ~np.all(np.isfinite(v), axis=1) for name, v in parts.items()}
            rows = np.flatnonzero(np.any(np.stack(list(bad.values())), axis=0))
            if rows.size:
                i = rows[0]
                names = [name for name, b in bad.items() if b[i]]
                raise ModelError(
                    f"model {self.name!r}: {' and '.join(names)} not finite at x = "
                    f"{Xs[i].tolist()}, u = {Us[i].tolist()}, r = {Rs[i].tolist()}"
                    + (f" (point {s + i + 1} of {X.shape[0]} of {where})" if where else ""))

    def fingerprint(self, count: int = 8) -> tuple[np.ndarray, np.ndarray]:
        """Points of the boxes and the plant's successors there: what tells plants apart.

        A saved pair keeps them (:class:`~ccm_casadi.pair.TrainedPair`), so that
        it is not used with another plant of the same sizes.

        Parameters
        ----------
        count : int
            Number of points (:func:`box_points` of ``𝒳 × 𝒰 × ℛ``).

        Returns
        -------
        points : ndarray, shape (count, n + m + l)
            Columns ``x``, ``u``, ``r``.
        successors : ndarray, shape (count, n)
            ``x+ = f(r, x) + g(r, x) u`` at each point.
        """
        points = box_points(np.vstack([self.state_box, self.input_box, self.parameter_box]),
                            count)
        return points, self._successors(points)

    def _successors(self, points: np.ndarray) -> np.ndarray:
        """``x+`` at each row ``(x, u, r)`` of ``points``, shape ``(rows, n)``."""
        n, m, P = self.n, self.m, points.T
        out = self._step.map(points.shape[0])(P[:n], P[n:n + m], P[n + m:])
        return np.array(out).T.reshape(-1, n)

    def fingerprint_mismatch(self, points, successors, rtol: float = 1e-7) -> str:
        """Where this plant or its boxes do not give ``successors`` at ``points`` ('' if not).

        Parameters
        ----------
        points, successors : array_like
            As returned by :meth:`fingerprint` (of this plant or another).
        rtol : float
            Relative tolerance (of the larger of the two successors and 1);
            a NaN matches a NaN.

        Returns
        -------
        str
            Empty when the plant matches; else the sizes that differ, the boxes
            (the points are not those of this plant's boxes), or the first
            point where the successors differ, with both.
        """
        points, successors = (np.atleast_2d(np.asarray(v, dtype=float))
                              for v in (points, successors))
        n, k = self.n, self.n + self.m + self.l
        if (points.shape[0] < 1 or points.shape[1:] != (k,)
                or successors.shape != (points.shape[0], n)):
            return (f"{points.shape[0]} points of {points.shape[1:]} and successors of "
                    f"{successors.shape[1:]} entries, for a plant of {n} states, {self.m} "
                    f"inputs, {self.l} parameters")
        boxes = np.vstack([self.state_box, self.input_box, self.parameter_box])
        expected = box_points(boxes, points.shape[0])
        width = np.maximum(boxes[:, 1] - boxes[:, 0], 1e-300)
        if not np.all(np.abs(points - expected) <= 1e-12 * (width + np.abs(expected))):
            return "the saved points are not those of this plant's boxes (another box)"
        ours = self._successors(points)
        scale = np.maximum(np.maximum(np.abs(ours), np.abs(successors)), 1.0)
        same = ((np.abs(ours - successors) <= rtol * scale) | (ours == successors)
                | (np.isnan(ours) & np.isnan(successors)))
        bad = np.flatnonzero(~np.all(same, axis=1))
        if not bad.size:
            return ""
        i = bad[0]
        return (f"at x = {points[i, :n].tolist()}, u = {points[i, n:n + self.m].tolist()}, "
                f"r = {points[i, n + self.m:].tolist()} this plant gives x+ = "
                f"{ours[i].tolist()}, the saved one {successors[i].tolist()}")

    def contains_state(self, x, tol: float = 0.0) -> bool:
        """Whether ``x`` lies in the state box.

        Parameters
        ----------
        x : array_like
            A state.
        tol : float
            Tolerance added to each side of the box.

        Returns
        -------
        bool
        """
        return _inside(x, self.state_box, tol)

    def contains_parameter(self, r, tol: float = 0.0) -> bool:
        """Whether ``r`` lies in the parameter box.

        Parameters
        ----------
        r : array_like
            A parameter value.
        tol : float
            Tolerance added to each side of the box.

        Returns
        -------
        bool
        """
        return _inside(r, self.parameter_box, tol)

    def clip_input(self, u) -> np.ndarray:
        """``u`` saturated to the input box.

        Parameters
        ----------
        u : array_like
            An input.

        Returns
        -------
        ndarray
        """
        return np.clip(np.asarray(u, dtype=float), self.input_box[:, 0], self.input_box[:, 1])


def box_points(box, count: int) -> np.ndarray:
    """Deterministic points spread over a box (Halton's sequence, unscrambled).

    Parameters
    ----------
    box : array_like, shape (d, 2)
        Lower and upper bound of each coordinate.
    count : int
        Number of points.

    Returns
    -------
    ndarray, shape (count, d)
        The points (the sequence's first point, the lower corner, skipped).
    """
    from scipy.stats import qmc  # 1.3 s to import: only when asked

    box = np.asarray(box, dtype=float).reshape(-1, 2)
    sampler = qmc.Halton(d=box.shape[0], scramble=False)
    sampler.fast_forward(1)
    return box[:, 0] + sampler.random(count) * (box[:, 1] - box[:, 0])


def _inside(v, box, tol) -> bool:
    v = np.asarray(v, dtype=float).reshape(-1)
    return v.shape[0] == box.shape[0] and bool(np.all(np.isfinite(v))) and bool(
        np.all(v >= box[:, 0] - tol) and np.all(v <= box[:, 1] + tol))


def _zero_everywhere(expr, symbols, model) -> bool:
    """Structural check failed: evaluate ``expr`` on random points of the boxes."""
    fun = ca.Function("second", list(symbols), [ca.densify(expr)])
    rng = np.random.default_rng(0)
    for _ in range(20):
        args = [rng.uniform(b[:, 0], b[:, 1]) for b in
                (model.state_box, model.input_box, model.parameter_box)]
        if np.max(np.abs(np.array(fun(*args)))) > 1e-12:
            return False
    return True


def load_model(path) -> Model:
    """Load the ``model`` object defined by a Python file in ``problems/``.

    Parameters
    ----------
    path : str or Path
        A Python file that defines a module-level :class:`Model` named ``model``.

    Returns
    -------
    Model
        The model, with ``source_hash`` set to the SHA-256 of the file.
    """
    path = Path(path)
    if path.is_dir():
        raise ModelError(f"model file {path} is a folder, not a Python file")
    if not path.is_file():
        raise ModelError(f"model file {path} does not exist")
    if path.suffix != ".py":
        raise ModelError(f"model file {path} is not a Python file (a .py file defining "
                         "`model = Model(...)`)")
    spec = importlib.util.spec_from_file_location(f"ccm_problem_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except ModelError:
        raise
    except SystemExit as exc:  # sys.exit() in the model file must not end the program silently
        raise ModelError(f"model file {path} called sys.exit({exc.code!r}) while loading; "
                         "it must define `model = Model(...)` instead") from None
    except Exception as exc:
        raise ModelError(f"model file {path} failed to load: {exc}") from exc
    model = getattr(module, "model", None)
    if not isinstance(model, Model):
        raise ModelError(f"model file {path} must define `model = Model(...)`")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    object.__setattr__(model, "source_hash", digest)
    return model

