"""Shared solver plumbing: IPOPT options and one statistics record for every solver.

Every module that calls IPOPT builds its options with :func:`ipopt_options`
and reports what the solver did with :class:`SolverStats` (the cvxpy idea of
one statistics type for all solvers), so a user reads ``success``,
``status``, ``iterations`` and ``seconds`` the same way everywhere.
:func:`one_blas_thread` limits every BLAS the solvers use to one thread.
"""

from __future__ import annotations

import contextlib
import ctypes
from dataclasses import dataclass

from threadpoolctl import LibController, register, threadpool_limits

__all__ = ["ipopt_options", "SolverStats", "one_blas_thread"]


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
