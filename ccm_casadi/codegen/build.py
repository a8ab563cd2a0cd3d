"""Compiling the generated controller into a shared library."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

from ..errors import BuildError
from .settings import ExportedController

__all__ = ["build_shared_library", "first_error_line"]


def first_error_line(stderr: str) -> str:
    """The compiler's first error message, as one line.

    Parameters
    ----------
    stderr : str
        The compiler's standard error.

    Returns
    -------
    str
        The first line that contains ``error`` (else the first non-empty line,
        else ``"no message"``), stripped.
    """
    lines = [line.strip() for line in stderr.splitlines() if line.strip()]
    for line in lines:
        if "error" in line.lower():
            return line
    return lines[0] if lines else "no message"


def build_shared_library(exported: ExportedController, library=None, cc: str = "cc",
                         cflags=("-std=c99", "-O2"), diagnostics: bool = True) -> Path:
    """Compile the generated controller into a shared library (for ``ctypes``).

    Parameters
    ----------
    exported : ExportedController
        Paths returned by :func:`~ccm_casadi.codegen.export_controller`.
    library : str or Path, optional
        Output file; default ``libccm_controller.so`` in the export folder.
    cc : str
        C compiler command.
    cflags : sequence of str
        Compiler flags (``-fPIC -shared`` and ``-lm`` are added).
    diagnostics : bool
        Define ``CCM_WITH_DIAGNOSTICS`` (exports ``ccm_control_diagnostics`` too).

    Returns
    -------
    Path
        The library.

    Raises
    ------
    BuildError
        If the compiler is missing or fails; the one-line message holds the
        compiler's first error line (the whole output is in ``stderr`` of the
        exception).
    """
    library = Path(library) if library is not None else exported.directory / "libccm_controller.so"
    if shutil.which(cc) is None:
        raise BuildError(f"C compiler {cc!r} not found")
    cmd = [cc, *cflags, "-fPIC", "-shared", *(["-DCCM_WITH_DIAGNOSTICS"] if diagnostics else []),
           "-o", str(library), str(exported.source), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        error = BuildError(f"{cc} failed (exit {proc.returncode}) on {exported.source}: "
                           f"{first_error_line(proc.stderr)}")
        error.stderr = proc.stderr
        error.command = cmd
        raise error
    return library
