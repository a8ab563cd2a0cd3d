"""The compiled controller from Python, through ``ctypes``.

:class:`CController` calls ``ccm_control`` (or ``ccm_control_diagnostics``) of
a library built by :func:`~ccm_casadi.codegen.build_shared_library`;
:class:`CClosedLoopController` gives it the interface of
:func:`~ccm_casadi.closed_loop.simulate`, so a closed loop can run with the C
controller in place of :class:`~ccm_casadi.geodesic.GeodesicController`.
"""

from __future__ import annotations

import ctypes
import tempfile
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..curves import GeodesicSettings
from ..model import Model
from .build import build_shared_library
from .settings import OUTSIDE_BOX_FLAG, RETURN_CODES, ExportSettings, as_export_settings
from .sources import export_controller

__all__ = ["CControlResult", "CController", "CClosedLoopResult", "CClosedLoopController"]

_FALLBACK_CODES = (RETURN_CODES["CCM_ERR_NOT_CONVERGED"], RETURN_CODES["CCM_ERR_NONFINITE_CONTROL"])


@dataclass(frozen=True)
class CControlResult:
    """Outcome of one call of the compiled controller.

    "Codes 1 and 3" below are :attr:`solve_code` values: a code with the
    outside-the-box flag (6, 7) has the meaning of its code without it.

    Parameters
    ----------
    code : int
        Return code of ``ccm_control`` (see :data:`RETURN_CODES`): 0 to 3, plus
        ``CCM_FLAG_OUTSIDE_BOX`` (4) when an input lay outside its box.
    u : numpy.ndarray, shape (m,)
        The saturated control.
    energy : float
        Energy of the curve used (NaN without diagnostics or on codes 1 and 3).
    newton_steps : int
        Newton iterations (-1 without diagnostics).
    evaluations : int
        Kernel evaluations of the whole curve (-1 without diagnostics).
    interior : numpy.ndarray or None
        Interior Chebyshev coefficients ``z`` (None without diagnostics).
    u_unsaturated : numpy.ndarray or None
        ``u_ref + ∫ K γ' ds`` before saturation (NaN on codes 1 and 3; None
        without diagnostics).
    """

    code: int
    u: np.ndarray
    energy: float
    newton_steps: int
    evaluations: int
    interior: np.ndarray | None
    u_unsaturated: np.ndarray | None = None

    @property
    def outside_box(self) -> bool:
        """Whether ``x``, ``x_ref`` or ``r_hat`` lay outside its certified box (code flag 4)."""
        return bool(self.code & OUTSIDE_BOX_FLAG)

    @property
    def solve_code(self) -> int:
        """The return code without the outside-the-box flag (0 to 3)."""
        return self.code & ~OUTSIDE_BOX_FLAG


class CController:
    """The compiled ``ccm_control`` called through ``ctypes``.

    Parameters
    ----------
    library : str or Path
        Shared library built by :func:`~ccm_casadi.codegen.build_shared_library`.
    model : Model
        The plant the controller was generated for (sizes).
    n_interior : int, optional
        Length of ``z``; needed for the diagnostics (``n (D - 1)``).

    Notes
    -----
    The inputs are copied into buffers allocated once, whose ``ctypes``
    pointers are cached (building a pointer costs microseconds in ``ctypes``).
    """

    def __init__(self, library, model: Model, n_interior: int | None = None):
        self.model = model
        n, m, l = model.n, model.m, model.l
        self._lib = ctypes.CDLL(str(library))
        self._sizes = (n, n, m, l)
        self._in = np.zeros(2 * n + m + l)  # x, x_ref, u_ref, r_hat back to back
        self._u = np.zeros(m)
        dp = ctypes.POINTER(ctypes.c_double)
        base, step = self._in.ctypes.data, self._in.itemsize
        offsets = np.concatenate([[0], np.cumsum(self._sizes)[:-1]])
        self._ptrs = [ctypes.cast(base + step * int(o), dp) for o in offsets]
        self._ptrs.append(self._u.ctypes.data_as(dp))
        self._call = self._lib.ccm_control
        self._call.argtypes = [dp] * 5
        self._call.restype = ctypes.c_int
        self._diag = None
        self.n_interior = n_interior
        if n_interior is not None and hasattr(self._lib, "ccm_control_diagnostics"):
            self._diag = self._lib.ccm_control_diagnostics
            ip = ctypes.POINTER(ctypes.c_int)
            self._diag.argtypes = [dp] * 6 + [ip, ip, dp, dp]
            self._diag.restype = ctypes.c_int
            self._energy, self._steps, self._evals = ctypes.c_double(), ctypes.c_int(), \
                ctypes.c_int()
            self._z = np.zeros(n_interior)
            self._u_raw = np.zeros(m)
            self._diag_args = (ctypes.byref(self._energy), ctypes.byref(self._steps),
                               ctypes.byref(self._evals), self._z.ctypes.data_as(dp),
                               self._u_raw.ctypes.data_as(dp))

    @property
    def has_diagnostics(self) -> bool:
        """Whether calls go through ``ccm_control_diagnostics`` (energy, steps, ``z``)."""
        return self._diag is not None

    def control(self, x, x_ref, u_ref, r_hat) -> CControlResult:
        """Call the C controller.

        Parameters
        ----------
        x : array_like, shape (n,)
            Current state.
        x_ref : array_like, shape (n,)
            Reference state.
        u_ref : array_like, shape (m,)
            Reference input.
        r_hat : array_like, shape (l,)
            Parameter estimate.

        Returns
        -------
        CControlResult
            Return code, control and (with diagnostics) the solve's statistics.
        """
        args = (x, x_ref, u_ref, r_hat)
        try:  # fast path: four 1-D arrays of the right sizes
            if tuple(len(a) for a in args) != self._sizes:
                raise ValueError
            np.concatenate(args, out=self._in)
        except (ValueError, TypeError):
            parts = [np.asarray(v, dtype=float).reshape(-1) for v in args]
            for part, size, name in zip(parts, self._sizes, ("x", "x_ref", "u_ref", "r_hat"),
                                        strict=True):
                if part.size != size:
                    raise ValueError(f"{name} has {part.size} entries, expected {size}") from None
            np.concatenate(parts, out=self._in)
        u = self._u
        if self._diag is None:
            code = int(self._call(*self._ptrs))
            return CControlResult(code, u.copy(), float("nan"), -1, -1, None)
        code = int(self._diag(*self._ptrs, *self._diag_args))
        return CControlResult(code, u.copy(), float(self._energy.value), int(self._steps.value),
                              int(self._evals.value), self._z.copy(), self._u_raw.copy())


@dataclass(frozen=True)
class CClosedLoopResult:
    """One step of :class:`CClosedLoopController`, shaped like a ``GeodesicResult``.

    Codes are meant without the outside-the-box flag (see :class:`CControlResult`).

    Parameters
    ----------
    u : numpy.ndarray, shape (m,)
        The saturated control computed by the C code.
    u_unsaturated : numpy.ndarray, shape (m,)
        The control before saturation (NaN on return codes 1 and 3).
    saturated : bool
        Whether ``u`` differs from ``u_unsaturated`` (the saturation acted; also
        true on codes 1 and 3, where no unsaturated control exists).
    energy : float
        Energy of the curve used (NaN on codes 1 and 3).
    distance : float
        ``sqrt(energy)``: the Riemannian distance when the solve converged.
    fallback : bool
        Whether the geodesic was replaced (return code 2 or 3, with or without
        the outside-the-box flag).
    code : int
        Return code of ``ccm_control`` (see :data:`RETURN_CODES`).
    outside_box : bool
        Whether ``x``, ``x_ref`` or ``r_hat`` lay outside its certified box
        (``CCM_FLAG_OUTSIDE_BOX`` in ``code``); the control is still finite
        and saturated.
    newton_steps : int
        Newton iterations of the C solve.
    interior : numpy.ndarray, shape (n (D - 1),)
        Interior Chebyshev coefficients of the curve used.
    """

    u: np.ndarray
    u_unsaturated: np.ndarray
    saturated: bool
    energy: float
    distance: float
    fallback: bool
    code: int
    newton_steps: int
    interior: np.ndarray
    outside_box: bool = False


class CClosedLoopController:
    """The compiled controller with the interface :func:`~ccm_casadi.closed_loop.simulate` uses.

    It lets the closed loop run with the C code in place of
    :class:`~ccm_casadi.geodesic.GeodesicController`: :meth:`control` returns
    ``u``, ``distance``, ``saturated`` and ``fallback`` like the Python
    controller, plus the C return ``code``.

    Parameters
    ----------
    controller : CController
        A controller loaded from a library built with diagnostics
        (``build_shared_library(..., diagnostics=True)`` and ``n_interior``
        given), which reports the energy and the unsaturated control.

    Raises
    ------
    ValueError
        If ``controller`` has no diagnostics.

    Notes
    -----
    The C solve always starts at the straight line (it keeps no state), so
    :meth:`reset` does nothing; the Python controller's warm start changes
    only where its IPOPT starts, not the (unique) geodesic it finds.
    """

    def __init__(self, controller: CController):
        if not controller.has_diagnostics:
            raise ValueError("CClosedLoopController needs a library built with diagnostics "
                             "(build_shared_library(..., diagnostics=True)) and a CController "
                             "given n_interior")
        self.controller = controller
        self.model = controller.model
        self._keep = None  # a temporary build folder owned by this object, if any

    @classmethod
    def build(cls, model: Model, metric: ca.Function,
              settings: ExportSettings | GeodesicSettings | None = None, directory=None,
              cc: str = "cc", cflags=("-std=c99", "-O2")) -> CClosedLoopController:
        """Export, compile (with diagnostics) and load the C controller.

        Parameters
        ----------
        model : Model
            The plant.
        metric : casadi.Function
            ``(x, r) -> (M, K)``.
        settings : ExportSettings or GeodesicSettings or None
            Export settings (see :func:`~ccm_casadi.codegen.export_controller`).
        directory : str or Path, optional
            Folder for the sources and the library; default a temporary folder
            removed when this object is garbage collected.
        cc : str
            C compiler command.
        cflags : sequence of str
            Compiler flags.

        Returns
        -------
        CClosedLoopController
            The loaded controller.
        """
        settings = as_export_settings(settings)
        keep = None
        if directory is None:
            keep = tempfile.TemporaryDirectory(prefix="ccm_c_")
            directory = keep.name
        exported = export_controller(model, metric, settings, directory)
        library = build_shared_library(exported, cc=cc, cflags=cflags, diagnostics=True)
        n_interior = model.n * (settings.geodesic.degree - 1)
        self = cls(CController(library, model, n_interior=n_interior))
        self._keep = keep
        return self

    def reset(self) -> None:
        """Nothing to forget: every C solve starts at the straight line."""

    def control(self, x, x_ref, u_ref, r_hat) -> CClosedLoopResult:
        """Call the C controller and report the step like the Python controller.

        Parameters
        ----------
        x : array_like, shape (n,)
            Current state.
        x_ref : array_like, shape (n,)
            Reference state ``x*``.
        u_ref : array_like, shape (m,)
            Reference input ``u*``.
        r_hat : array_like, shape (l,)
            Parameter estimate ``r̂``.

        Returns
        -------
        CClosedLoopResult
            Control, distance, saturation and fallback flags, return code.
        """
        res = self.controller.control(x, x_ref, u_ref, r_hat)
        energy = res.energy
        distance = float(np.sqrt(max(energy, 0.0))) if np.isfinite(energy) else float("nan")
        return CClosedLoopResult(
            u=res.u, u_unsaturated=res.u_unsaturated,
            saturated=not np.array_equal(res.u, res.u_unsaturated), energy=energy,
            distance=distance,
            fallback=res.solve_code in _FALLBACK_CODES, code=res.code,
            newton_steps=res.newton_steps, interior=res.interior, outside_box=res.outside_box)
