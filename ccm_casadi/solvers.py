"""Shared solver plumbing: IPOPT options and one statistics record for every solver.

Every module that calls IPOPT builds its options with :func:`ipopt_options`
and reports what the solver did with :class:`SolverStats` (the cvxpy idea of
one statistics type for all solvers), so a user reads ``success``,
``status``, ``iterations`` and ``seconds`` the same way everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ipopt_options", "SolverStats"]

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
