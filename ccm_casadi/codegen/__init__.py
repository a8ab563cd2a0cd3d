"""The geodesic controller as plain C99 (issue 5), generated with CasADi.

Modules: :mod:`~ccm_casadi.codegen.settings` (settings, return codes),
:mod:`~ccm_casadi.codegen.kernels` (the CasADi kernels),
:mod:`~ccm_casadi.codegen.sources` (the files, from the C templates in
``templates/``), :mod:`~ccm_casadi.codegen.build` (the compiler call),
:mod:`~ccm_casadi.codegen.wrapper` (``ctypes``) and
:mod:`~ccm_casadi.codegen.cli` (the command line).

:func:`export_controller` writes, into one folder,

``ccm_controller.h``
    The single entry point ``ccm_control`` and its return codes.
``ccm_controller.c``
    CasADi-generated kernels (``casadi.CodeGenerator``) for the energy, its
    gradient and Hessian in the interior Chebyshev coefficients, and the
    integrated feedback, followed by a fixed driver: a damped Newton method.
``example_main.c`` and ``Makefile``
    A demo reading ``x, x_ref, u_ref, r_hat`` groups from stdin and printing
    ``code u``; ``make`` builds it with ``cc -std=c99 -O2 … -lm``.

The code needs only ``<math.h>``: no IPOPT, no CasADi runtime, no allocation.

``python -m ccm_casadi.codegen SCENARIO --out DIR`` (or the older
``python -m ccm_casadi.export_c``) writes them for a
scenario's trained metric (``reports/NAME/metric.casadi``, written by
``python -m ccm_casadi.run NAME``; ``--metric`` overrides it). From Python,
:class:`CController` calls the compiled library through ``ctypes``, and
:class:`CClosedLoopController` wraps it with the interface of
:func:`~ccm_casadi.closed_loop.simulate`, so a closed loop can run with the C
controller in place of :class:`~ccm_casadi.geodesic.GeodesicController`.

Why damped Newton and not ``sqpmethod`` + ``qrqp``
--------------------------------------------------
With the endpoints eliminated the geodesic is an *unconstrained* minimisation
of a smooth energy in ``n (D - 1)`` variables (6 for the CSTR with ``D = 4``)
whose minimiser is, on the boxes, unique and close to the straight line. So the
leanest code-generatable solver is Newton's method with the exact Hessian, a
Cholesky factorisation (shifted if it is not positive definite) and an Armijo
backtracking line search, started from the straight line. CasADi generates
one kernel for a single quadrature node ``(gamma, v = gamma', r) -> (phi, ∇phi,
∇²phi, K v, ∂(K v))``, where ``phi = vᵀ M(gamma, r) v``, with the network's shared
subexpressions computed once. A fixed C driver (about 200 lines) loops over
the nodes and applies the chain rule with constant basis tables to get
``E(z)``, ``∇E``, ``∇²E``, ``du`` and ``∂du/∂z``, then takes the Newton steps.
``sqpmethod`` + ``qrqp`` would take the same Newton steps through a general QP
solver, with its own memory handling and bookkeeping; the issue measured that
at about 0.5 ms per call. Inlining the whole energy into one kernel instead of
looping over the nodes made the C code 7 times longer (120 000 lines, 78 s to
compile) and 30% slower.

Two cost savers, both measured:

* a step ``p`` whose estimated remaining error ``‖p‖ (‖p‖ + ‖z - z_H‖)`` is below
  ``solution_tol`` is taken without evaluating anything more, and ``du`` is moved
  by ``(∂du/∂z) p`` (the first-order term; what is left is of order
  ``‖p‖²``). Once the steps are below ``chord_tol``, the next point is evaluated
  without its Hessian (chord step with the last factorisation, about 60% of
  the cost of an evaluation); ``z_H`` is where that Hessian was evaluated.
  This saves about 10% on average;
* ``fast_tanh``: the network's ``tanh`` are a third of a kernel's cost; a version
  with libm's accuracy (relative error below 5e-16) saves about 15%.

Measured on the CSTR with random tanh MLP metrics of the trained network's
shape (3 x 15 hidden units, ``M = 0.1 I + L Lᵀ``), on 2000 random points of the
state, reference and parameter boxes: 2 to 5 Newton steps (median 3), never a
line-search backtrack, every solve converged; ``max |u_C - u_Python|`` about
2e-10 over 1000 points (IPOPT at ``tol = 1e-12``); median 20–27 µs per call
(``-O2``, depending on the metric, ``benchmarks/bench_controller.py``). The
cap ``max_newton_steps = 20`` is therefore a margin that bounds the worst-case
run time; reaching it is reported (return code 2) and the straight-line
control used instead.

Inputs outside the certified boxes (``x`` or ``x_ref`` outside the state
box, ``r_hat`` outside the parameter box, however far) add the flag
``CCM_FLAG_OUTSIDE_BOX`` (4) to the return code; the control is computed
as without it, finite and saturated.
"""


from .build import build_shared_library
from .cli import load_metric, main
from .settings import OUTSIDE_BOX_FLAG, RETURN_CODES, ExportedController, ExportSettings
from .sources import export_controller, generate_sources
from .wrapper import CClosedLoopController, CClosedLoopResult, CController, CControlResult

__all__ = ["ExportSettings", "ExportedController", "CControlResult", "CController",
           "CClosedLoopResult", "CClosedLoopController", "RETURN_CODES", "OUTSIDE_BOX_FLAG",
           "generate_sources", "export_controller", "build_shared_library", "load_metric",
           "main"]
