"""Shared solver plumbing: IPOPT options and one statistics record for every solver.

Every module that calls IPOPT builds its options with :func:`ipopt_options`
and reports what the solver did with :class:`SolverStats` (the cvxpy idea of
one statistics type for all solvers), so a user reads ``success``,
``status``, ``iterations`` and ``seconds`` the same way everywhere.
:func:`one_blas_thread` limits every BLAS the solvers use to one thread.
:class:`BufferedCall` evaluates a CasADi Function on NumPy arrays without a
``DM`` per call (the online solvers' inner loops).
"""

from __future__ import annotations

import contextlib
import ctypes
from dataclasses import dataclass

import numpy as np
from threadpoolctl import LibController, register, threadpool_limits

__all__ = ["ipopt_options", "SolverStats", "one_blas_thread", "BufferedCall"]


class _CasadiOpenBLAS(LibController):
    """threadpoolctl's handle on the OpenBLAS that CasADi bundles for IPOPT's MUMPS.

    CasADi's wheels ship it renamed (``libcasadi-tp-openblas``), so threadpoolctl
    does not recognise it by itself.
    """

    user_api = "blas"
    internal_api = "openblas"
    filename_prefixes = ("libcasadi-tp-openblas",)

    def get_num_threads(self):
        return self.dynlib.openblas_get_num_threads()

    def set_num_threads(self, num_threads):
        self.dynlib.openblas_set_num_threads(num_threads)

    def get_version(self):
        config = getattr(self.dynlib, "openblas_get_config", None)
        if config is None:
            return None
        config.restype = ctypes.c_char_p
        words = (config() or b"").decode().split()
        return words[1] if len(words) > 1 else None


register(_CasadiOpenBLAS)


@contextlib.contextmanager
def one_blas_thread():
    """Run the block with one thread in every BLAS, NumPy's and CasADi's own.

    A product's summation order, hence its last bits, depends on the thread
    count. IPOPT's plugin (which loads CasADi's OpenBLAS) is loaded first, so
    that threadpoolctl finds that library too. Measured: the paper example's
    seed 0 trained in a process whose CasADi OpenBLAS ran two threads (MUMPS's
    factorisations) ended 1.1e-10 away from the same seed trained on a Dask
    worker (where Dask sets ``OPENBLAS_NUM_THREADS=1``); with this limit both
    give the same weights to the bit.
    """
    import casadi as ca

    x = ca.MX.sym("x")   # made once, so the plugin is loaded (load_nlpsol warns if it was)
    ca.nlpsol("load_ipopt", "ipopt", {"x": x, "f": x * x}, {"print_time": False})
    with threadpool_limits(limits=1, user_api="blas"):
        yield

# IPOPT return statuses that mean "solved" (CasADi's ``return_status``).
_SOLVED = frozenset({"Solve_Succeeded", "Solved_To_Acceptable_Level"})


def ipopt_options(*, tol: float | None = None, max_iter: int | None = None,
                  print_level: int = 0, extra: dict | None = None, **casadi) -> dict:
    """Options for ``casadi.nlpsol(..., "ipopt", ..., opts)``.

    Parameters
    ----------
    tol : float or None
        IPOPT ``tol``; ``None`` keeps IPOPT's default.
    max_iter : int or None
        IPOPT ``max_iter``; ``None`` keeps IPOPT's default.
    print_level : int
        IPOPT ``print_level`` (0 is silent). The banner is always suppressed.
    extra : dict or None
        Further IPOPT options, names without the ``ipopt.`` prefix, applied
        last so that a user's settings win.
    **casadi
        Options of CasADi's ``nlpsol`` itself (for example
        ``error_on_fail=False``), passed as they are.

    Returns
    -------
    dict
        The option dictionary. ``print_time`` is off unless given.
    """
    opts = {"print_time": False, "ipopt.print_level": int(print_level), "ipopt.sb": "yes"}
    if tol is not None:
        opts["ipopt.tol"] = float(tol)
    if max_iter is not None:
        opts["ipopt.max_iter"] = int(max_iter)
    opts.update(casadi)
    opts.update({f"ipopt.{k}": v for k, v in (extra or {}).items()})
    return opts


@dataclass(frozen=True)
class SolverStats:
    """What one solve did, in the same fields for every solver.

    Attributes
    ----------
    solver : str
        The solver's name (``"ipopt"``, ``"newton"``, ``"clarabel"`` …).
    success : bool
        Whether the solver reports a solution.
    status : str
        The solver's own status text.
    iterations : int
        Iterations taken.
    seconds : float
        Wall time of the solve.
    """

    solver: str
    success: bool
    status: str
    iterations: int
    seconds: float

    @classmethod
    def from_casadi(cls, stats: dict, seconds: float | None = None,
                    solver: str = "ipopt") -> SolverStats:
        """Read CasADi's ``Function.stats()`` of an ``nlpsol``.

        Parameters
        ----------
        stats : dict
            The dictionary ``solver.stats()`` returns after a call.
        seconds : float or None
            Wall time measured by the caller; ``None`` takes CasADi's
            ``t_wall_total`` when present, else 0.
        solver : str
            Name stored in :attr:`solver`.

        Returns
        -------
        SolverStats
        """
        status = str(stats.get("return_status", "unknown"))
        success = bool(stats.get("success", status in _SOLVED))
        if seconds is None:
            seconds = float(stats.get("t_wall_total", 0.0) or 0.0)
        return cls(solver=solver, success=success, status=status,
                   iterations=int(stats.get("iter_count", 0) or 0), seconds=float(seconds))


class BufferedCall:
    """A CasADi Function called on NumPy arrays through ``Function.buffer``.

    ``f(a, b)`` from Python converts every argument to a ``DM`` and every
    result back (about 60 µs a call, measured); the buffer reads the inputs
    from, and writes the outputs into, NumPy arrays it holds (about 2 µs).
    The function is evaluated by the same code, so the values are the same
    to the bit (tested). Built lazily and not pickled: the buffer holds raw
    pointers into this process's arrays.

    Parameters
    ----------
    function : casadi.Function
        A function whose inputs and outputs are all dense.

    Raises
    ------
    ValueError
        If an input or an output is sparse.
    """

    def __init__(self, function):
        dense = ([function.sparsity_in(i).is_dense() for i in range(function.n_in())]
                 + [function.sparsity_out(i).is_dense() for i in range(function.n_out())])
        if not all(dense):
            raise ValueError(f"{function.name()}: BufferedCall needs dense inputs and outputs")
        self.function = function
        self._buffer = None

    def _build(self):
        f = self.function
        self._in = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self._out = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        self._buffer, self._eval = f.buffer()
        for i, a in enumerate(self._in):
            self._buffer.set_arg(i, memoryview(a))
        for i, a in enumerate(self._out):
            self._buffer.set_res(i, memoryview(a))

    def __call__(self, *args):
        """Evaluate at ``args`` (array_like, one per input, column-major for matrices).

        Returns
        -------
        ndarray or tuple of ndarray
            Each output's values, column-major, as new 1-D arrays (one array
            for a function with one output).
        """
        if self._buffer is None:
            self._build()
        for dst, a in zip(self._in, args, strict=True):
            dst[:] = np.asarray(a, dtype=float).ravel(order="F")
        self._eval()
        out = tuple(a.copy() for a in self._out)
        return out[0] if len(out) == 1 else out

    def __getstate__(self):
        return {"function": self.function, "_buffer": None}
