"""The neural network that represents the metric ``M(x, r)`` and gain ``K(x, r)``.

A multilayer perceptron with ``tanh`` hidden layers maps the normalised
``(x, r)`` to the entries of a lower-triangular ``L`` and of ``K``; the metric
is ``M = m_floor·I + L Lᵀ``, positive definite by construction and bounded
because the hidden layers are bounded. The same weights evaluate the network
at ``x`` and at ``x+`` (the paper's Siamese structure, Fig. 3).

The weights are one flat vector ``θ``; the network can be evaluated
symbolically in CasADi (for training and for the saved ``metric.casadi``) and
in batches with NumPy (for certificates on millions of points). Both give the
same numbers; a test checks it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .errors import ConfigError
from .model import Model
from .values import is_integer, is_integral

__all__ = ["MetricNetwork"]


@dataclass(frozen=True)
class MetricNetwork:
    """Architecture of the metric network (the weights are kept apart).

    Parameters
    ----------
    n, m, l : int
        State, input and parameter dimensions.
    x_box, r_box : ndarray, shapes (n, 2), (l, 2)
        Boxes used to normalise the inputs to ``[-1, 1]``.
    hidden_layers : list of int
        Width of each ``tanh`` hidden layer (the paper: three layers of 15).
    m_floor : float
        ``m`` in ``M = m I + L Lᵀ``: the smallest eigenvalue ``M`` can have.
    """

    n: int
    m: int
    l: int
    x_box: np.ndarray
    r_box: np.ndarray
    hidden_layers: list = field(default_factory=lambda: [15, 15, 15])
    m_floor: float = 0.05

    def __post_init__(self):
        widths = list(self.hidden_layers)
        if not widths or any(not is_integer(h) or h < 1 for h in widths):
            raise ConfigError(f"hidden_layers must be a non-empty list of positive integers, "
                              f"got {self.hidden_layers!r}")
        # 0 is allowed (M = L Lᵀ, not uniformly positive definite: the verifier proves nothing)
        if not (isinstance(self.m_floor, (int, float)) and np.isfinite(self.m_floor)
                and self.m_floor >= 0):
            raise ConfigError(f"m_floor must be a number ≥ 0, got {self.m_floor!r}")

    @classmethod
    def for_model(cls, model: Model, hidden_layers=(15, 15, 15), m_floor: float = 0.05):
        """The network for a plant.

        Parameters
        ----------
        model : Model
            The plant; gives dimensions and normalisation boxes.
        hidden_layers : sequence of int
            Width of each hidden layer.
        m_floor : float
            Smallest eigenvalue of ``M``.

        Returns
        -------
        MetricNetwork
        """
        wrong = ConfigError(f"hidden_layers must be a non-empty list of positive integers, "
                            f"got {hidden_layers!r}")
        if isinstance(hidden_layers, (str, bytes)):
            raise wrong
        try:  # integral floats (15.0, as TOML or JSON may give) become ints; nothing else does
            widths = [int(h) if is_integral(h) else h for h in hidden_layers]
        except TypeError:
            raise wrong from None
        return cls(model.n, model.m, model.l, model.state_box, model.parameter_box, widths,
                   float(m_floor))

    @property
    def sizes(self) -> list:
        """Widths of all layers, input to output."""
        n_out = self.n * (self.n + 1) // 2 + self.m * self.n
        return [self.n + self.l, *self.hidden_layers, n_out]

    @property
    def n_weights(self) -> int:
        """Length of the flat weight vector ``θ``."""
        s = self.sizes
        return sum(a * b + b for a, b in zip(s[:-1], s[1:], strict=True))

    def initial_weights(self, seed: int) -> np.ndarray:
        """Glorot-scaled random weights with ``L = I`` and ``K = 0`` at the start.

        Parameters
        ----------
        seed : int
            Seed of the random generator.

        Returns
        -------
        ndarray, shape (n_weights,)
        """
        rng = np.random.default_rng(seed)
        parts = []
        s = self.sizes
        for i, (a, b) in enumerate(zip(s[:-1], s[1:], strict=True)):
            last = i == len(s) - 2
            scale = (0.1 if last else 1.0) * np.sqrt(2.0 / (a + b))
            parts.append(rng.normal(0.0, scale, (b, a)).ravel())
            bias = np.zeros(b)
            if last:
                bias[self._diag_index()] = 1.0
            parts.append(bias)
        return np.concatenate(parts)

    def _diag_index(self) -> list:
        """Positions of ``L``'s diagonal among the outputs."""
        idx, k = [], 0
        for i in range(self.n):
            for j in range(i + 1):
                if i == j:
                    idx.append(k)
                k += 1
        return idx

    def _layers(self, theta):
        """Split ``θ`` into ``(W, b)`` per layer (works for NumPy and CasADi)."""
        out, k = [], 0
        s = self.sizes
        for a, b in zip(s[:-1], s[1:], strict=True):
            W = theta[k:k + a * b]
            k += a * b
            bias = theta[k:k + b]
            k += b
            out.append((W, bias, a, b))
        return out

    def symbolic(self, theta, x, r):
        """``(M, K)`` as CasADi expressions.

        Parameters
        ----------
        theta : casadi.MX or casadi.SX or array_like
            Flat weights.
        x, r : casadi expressions
            State (n×1) and parameter (l×1).

        Returns
        -------
        M : casadi expression, n×n
        K : casadi expression, m×n
        """
        lo = np.concatenate([self.x_box[:, 0], self.r_box[:, 0]])
        hi = np.concatenate([self.x_box[:, 1], self.r_box[:, 1]])
        h = (ca.vertcat(x, r) - lo) * (2.0 / (hi - lo)) - 1.0
        layers = self._layers(theta)
        for i, (W, b, a, o) in enumerate(layers):
            h = ca.mtimes(ca.reshape(W, o, a), h) + b
            if i < len(layers) - 1:
                h = ca.tanh(h)
        n, m = self.n, self.m
        entries = []
        k = 0
        for i in range(n):
            row = []
            for j in range(n):
                if j <= i:
                    row.append(h[k])
                    k += 1
                else:
                    row.append(0)
            entries.append(ca.horzcat(*row))
        L = ca.vertcat(*entries)
        M = self.m_floor * ca.DM.eye(n) + ca.mtimes(L, L.T)
        K = ca.reshape(h[k:k + m * n], n, m).T
        return M, K

    def casadi_function(self, theta) -> ca.Function:
        """The trained pair as a CasADi Function ``metric: (x, r) -> (M, K)``.

        Parameters
        ----------
        theta : array_like
            Flat weights.

        Returns
        -------
        casadi.Function
            Inputs ``x`` (n×1), ``r`` (l×1); outputs ``M`` (n×n), ``K`` (m×n).
        """
        x, r = ca.SX.sym("x", self.n), ca.SX.sym("r", self.l)
        M, K = self.symbolic(ca.DM(np.asarray(theta, float)), x, r)
        return ca.Function("metric", [x, r], [M, K], ["x", "r"], ["M", "K"])

    def batch(self, theta, dtype=np.float64):
        """NumPy batch evaluator ``(X, R) -> (M, K)`` of the network.

        Parameters
        ----------
        theta : array_like
            Flat weights.
        dtype : numpy dtype, optional
            Precision of the layers (default float64). ``np.float32`` is about
            5× faster on this kind of host (NumPy's float64 ``tanh`` is not
            vectorised on AVX2) and its outputs differ by about 1e-7 relative:
            for screening many points, not for training or certificates.
            ``M`` and ``K`` are returned in float64 either way.

        Returns
        -------
        callable
            ``(X (N,n), R (N,l)) -> (M (N,n,n), K (N,m,n))``.
        """
        theta = np.asarray(theta, dtype=float)
        layers = [(W.reshape(o, a, order="F").astype(dtype), b.astype(dtype))
                  for W, b, a, o in self._layers(theta)]
        lo = np.concatenate([self.x_box[:, 0], self.r_box[:, 0]])
        hi = np.concatenate([self.x_box[:, 1], self.r_box[:, 1]])
        n, m = self.n, self.m
        rows, cols = np.tril_indices(n)
        # CasADi fills L row by row; np.tril_indices is row-major too.

        def evaluate(X, R):
            h = (np.hstack([np.atleast_2d(X), np.atleast_2d(R)]) - lo) * (2.0 / (hi - lo)) - 1.0
            h = h.astype(dtype, copy=False)
            for i, (W, b) in enumerate(layers):
                h = h @ W.T + b
                if i < len(layers) - 1:
                    h = np.tanh(h)
            h = h.astype(np.float64, copy=False)
            N = h.shape[0]
            L = np.zeros((N, n, n))
            L[:, rows, cols] = h[:, :rows.size]
            M = self.m_floor * np.eye(n) + L @ np.swapaxes(L, 1, 2)
            K = h[:, rows.size:rows.size + m * n].reshape(N, m, n)
            return M, K

        return evaluate
