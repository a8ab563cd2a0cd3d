"""What the C export generates: its settings, the written files and the return codes."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..curves import GeodesicSettings

__all__ = ["ExportSettings", "ExportedController", "RETURN_CODES", "OUTSIDE_BOX_FLAG"]

#: Return codes of ``ccm_control``, by name. ``CCM_FLAG_OUTSIDE_BOX`` is a flag
#: added (bitwise or) to codes 0, 2 and 3 when a finite ``x``, ``x_ref`` or
#: ``r_hat`` lies outside its box (see :attr:`ExportSettings.check_boxes`).
RETURN_CODES = {
    "CCM_OK": 0,
    "CCM_ERR_NONFINITE_INPUT": 1,
    "CCM_ERR_NOT_CONVERGED": 2,
    "CCM_ERR_NONFINITE_CONTROL": 3,
    "CCM_FLAG_OUTSIDE_BOX": 4,
}

#: The bit of a return code that flags an input outside the certified boxes.
OUTSIDE_BOX_FLAG = RETURN_CODES["CCM_FLAG_OUTSIDE_BOX"]


@dataclass(frozen=True)
class ExportSettings:
    """What to generate and how the generated Newton solve stops.

    Parameters
    ----------
    geodesic : GeodesicSettings
        Curve degree, quadrature nodes and rule; must equal the Python
        controller's for the two to compute the same geodesic. (Its IPOPT
        options are not used by the C code.)
    max_newton_steps : int
        Cap on the Newton iterations (bounds the worst-case run time).
    solution_tol : float
        The solve ends (converged) with a step ``p`` whose estimated error
        ``‖p‖∞ (‖p‖∞ + ‖z - z_H‖∞)`` is at most this (``z_H``: where the Hessian
        in use was evaluated); the step is taken without a further evaluation.
    chord_tol : float
        Steps with ``‖p‖∞ + ‖z - z_H‖∞ ≤ chord_tol`` keep the factorised Hessian
        (chord steps) and evaluate only the gradient at the next point.
    grad_tol : float
        ``‖∇E‖∞ ≤ grad_tol`` ends the solve (converged).
    max_backtracks : int
        Cap on the step halvings of the Armijo line search in one iteration.
    armijo : float
        Sufficient-decrease constant of the line search.
    fast_tanh : bool
        Replace libm's ``tanh`` in the kernels by a version of the same accuracy
        (relative error < 5e-16) that is about twice as fast (the MLP's ``tanh``
        are a third of a kernel's time).
    cflags : str
        Compiler flags written into the ``Makefile``.
    check_boxes : bool
        Flag finite inputs outside the certified boxes (``x``, ``x_ref`` in the
        state box, ``r_hat`` in the parameter box) by adding
        ``CCM_FLAG_OUTSIDE_BOX`` (4) to the return code; the control is
        computed as without the flag. ``False`` generates the code of earlier
        versions, which does not look at the boxes.
    """

    geodesic: GeodesicSettings = field(default_factory=GeodesicSettings)
    max_newton_steps: int = 20
    solution_tol: float = 1e-10
    chord_tol: float = 1e-3
    grad_tol: float = 1e-13
    max_backtracks: int = 30
    armijo: float = 1e-4
    fast_tanh: bool = True
    cflags: str = "-std=c99 -O2 -Wall"
    check_boxes: bool = True

    def __post_init__(self):
        if (int(self.max_newton_steps) != self.max_newton_steps
                or not 1 <= self.max_newton_steps <= MAX_NEWTON_STEPS):
            raise ValueError(f"max_newton_steps must be an integer from 1 to "
                             f"{MAX_NEWTON_STEPS}, got {self.max_newton_steps}")
        if not (self.solution_tol > 0 and self.chord_tol >= 0 and self.grad_tol >= 0):
            raise ValueError("solution_tol must be positive, chord_tol and grad_tol "
                             "non-negative")
        if (int(self.max_backtracks) != self.max_backtracks
                or not 0 <= self.max_backtracks <= MAX_NEWTON_STEPS):
            raise ValueError(f"max_backtracks must be an integer from 0 to "
                             f"{MAX_NEWTON_STEPS}, got {self.max_backtracks}")
        if not (0 < self.armijo < 0.5):
            raise ValueError(f"armijo must lie in (0, 0.5), got {self.armijo}")


#: Largest ``max_newton_steps`` and ``max_backtracks``: a C ``int`` counts them, and a
#: larger cap would never end a geodesic in real time.
MAX_NEWTON_STEPS = 10_000
#: Largest number of the geodesic's unknowns ``n (degree − 1)`` the C kernel takes: it keeps
#: two ``nz × nz`` matrices of doubles on the stack (256 KiB at 128; a degree of 1 000 on a
#: two-state plant overflowed the stack at its first call).
MAX_UNKNOWNS = 128


@dataclass(frozen=True)
class ExportedController:
    """Paths of the generated files.

    Parameters
    ----------
    directory : Path
        The output folder.
    source : Path
        ``ccm_controller.c``.
    header : Path
        ``ccm_controller.h``.
    example : Path
        ``example_main.c``.
    makefile : Path
        ``Makefile``.
    """

    directory: Path
    source: Path
    header: Path
    example: Path
    makefile: Path


def as_export_settings(settings) -> ExportSettings:
    """``settings`` as :class:`ExportSettings`.

    Parameters
    ----------
    settings : ExportSettings or GeodesicSettings or None
        A ``GeodesicSettings`` is wrapped with default Newton settings, ``None``
        means all defaults.

    Returns
    -------
    ExportSettings
        The settings to generate with.

    Raises
    ------
    TypeError
        For any other type.
    """
    if settings is None:
        return ExportSettings()
    if isinstance(settings, GeodesicSettings):
        return ExportSettings(geodesic=settings)
    if isinstance(settings, ExportSettings):
        return settings
    raise TypeError(f"settings must be ExportSettings or GeodesicSettings, got {type(settings)}")
