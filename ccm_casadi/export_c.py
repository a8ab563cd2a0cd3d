"""The geodesic controller as plain C99 (issue 5), generated with CasADi.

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

``python -m ccm_casadi.export_c SCENARIO --out DIR`` writes them for a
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
"""

from __future__ import annotations

import argparse
import ctypes
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from .errors import CcmError, ScenarioError
from .geodesic import GeodesicController, GeodesicSettings
from .model import Model, load_model

__all__ = ["ExportSettings", "ExportedController", "CControlResult", "CController",
           "CClosedLoopResult", "CClosedLoopController", "RETURN_CODES", "generate_sources",
           "export_controller", "build_shared_library", "main"]

#: Return codes of ``ccm_control``, by name.
RETURN_CODES = {
    "CCM_OK": 0,
    "CCM_ERR_NONFINITE_INPUT": 1,
    "CCM_ERR_NOT_CONVERGED": 2,
    "CCM_ERR_NONFINITE_CONTROL": 3,
}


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

    def __post_init__(self):
        if int(self.max_newton_steps) != self.max_newton_steps or self.max_newton_steps < 1:
            raise ValueError(f"max_newton_steps must be a positive integer, "
                             f"got {self.max_newton_steps}")
        if not (self.solution_tol > 0 and self.chord_tol >= 0 and self.grad_tol >= 0):
            raise ValueError("solution_tol must be positive, chord_tol and grad_tol "
                             "non-negative")
        if int(self.max_backtracks) != self.max_backtracks or self.max_backtracks < 0:
            raise ValueError(f"max_backtracks must be a non-negative integer, "
                             f"got {self.max_backtracks}")
        if not (0 < self.armijo < 0.5):
            raise ValueError(f"armijo must lie in (0, 0.5), got {self.armijo}")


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


def _c_double(v: float) -> str:
    v = float(v)
    if not np.isfinite(v):
        raise ValueError(f"cannot write the non-finite constant {v} into C")
    return repr(v)


def _c_array(values) -> str:
    return "{" + ", ".join(_c_double(v) for v in np.asarray(values, dtype=float).ravel()) + "}"


_HEADER = """\
/*
 * ccm_controller.h -- adaptive contraction-based controller for plant "{name}"
 * (n = {n} states, m = {m} inputs, l = {l} parameters). Generated by ccm_casadi;
 * C99, depends only on libm, no allocation, reentrant (all state on the stack).
 *
 * Control law: u = u_ref + integral_0^1 K(gamma(s), r_hat) gamma'(s) ds, where
 * gamma is the geodesic from x_ref (s = 0) to x (s = 1) under the metric
 * M(., r_hat), a degree-{degree} Chebyshev polynomial whose energy is integrated
 * with {nodes} {quadrature} nodes; u is saturated to the input box
 *   {box}.
 * The geodesic is found by at most {max_newton} damped Newton steps started at the
 * straight line.
 */
#ifndef CCM_CONTROLLER_H
#define CCM_CONTROLLER_H

#ifdef __cplusplus
extern "C" {{
#endif

#define CCM_NX {n} /* length of x and x_ref */
#define CCM_NU {m} /* length of u_ref and u */
#define CCM_NR {l} /* length of r_hat */

/* Return codes of ccm_control. */
#define CCM_OK 0                    /* geodesic converged; u is the geodesic control */
#define CCM_ERR_NONFINITE_INPUT 1   /* an input is NaN or infinite; u = u_ref saturated
                                       (components of u_ref that are not finite: the
                                       midpoint of the input box) */
#define CCM_ERR_NOT_CONVERGED 2     /* the Newton solve did not reach its tolerance;
                                       u is the straight-line control, saturated */
#define CCM_ERR_NONFINITE_CONTROL 3 /* even the straight-line control is not finite
                                       (metric overflow at extreme inputs);
                                       u = u_ref saturated */

/*
 * Compute the control for state x and reference (x_ref, u_ref) at the
 * parameter estimate r_hat.
 *
 *   x      [CCM_NX]  current state
 *   x_ref  [CCM_NX]  reference state x*
 *   u_ref  [CCM_NU]  reference input u*
 *   r_hat  [CCM_NR]  parameter estimate
 *   u      [CCM_NU]  output: the control, always finite and inside the input box
 *
 * Returns one of the CCM_* codes above. x == x_ref gives u = u_ref (saturated)
 * exactly. The arrays must not overlap u.
 */
int ccm_control(const double *x, const double *x_ref, const double *u_ref,
                const double *r_hat, double *u);

#ifdef CCM_WITH_DIAGNOSTICS
/* Same as ccm_control, and reports the energy of the curve used, the Newton
   iterations, the kernel evaluations, the interior coefficients z
   (CCM_NZ = {nz} doubles) and the control before saturation, u_unsaturated
   [CCM_NU] = u_ref + integral K gamma' ds (NaN on codes 1 and 3). Compiled
   only with -DCCM_WITH_DIAGNOSTICS. */
#define CCM_NZ {nz}
int ccm_control_diagnostics(const double *x, const double *x_ref, const double *u_ref,
                            const double *r_hat, double *u, double *energy,
                            int *newton_steps, int *evaluations, double *z,
                            double *u_unsaturated);
#endif

#ifdef __cplusplus
}}
#endif

#endif /* CCM_CONTROLLER_H */
"""

_DRIVER = """
/* ======================================================================
 * Driver: damped Newton on the interior Chebyshev coefficients z.
 * ====================================================================== */

#define NX {n}
#define NU {m}
#define NR {l}
#define NZ {nz}
#define NQ {nq}
#define NB {nb}
#define NW (2 * NX)
#define MAX_NEWTON {max_newton}
#define MAX_BACKTRACK {max_backtracks}
#define SOLUTION_TOL {solution_tol}
#define CHORD_TOL {chord_tol}
#define GRAD_TOL {grad_tol}
#define ARMIJO {armijo}
#define REL_ROUND 1e-14 /* rounding allowance of the sufficient-decrease test */
#define MAX_SHIFTS 60

#define SZ_ARG {sz_arg}
#define SZ_RES {sz_res}
#define SZ_IW {sz_iw}
#define SZ_W {sz_w}

static const double ccm_u_lo[NU] = {u_lo};
static const double ccm_u_hi[NU] = {u_hi};
static const double ccm_s[NQ] = {s_nodes};
static const double ccm_w[NQ] = {w_nodes};
/* b_k(t_q) and d b_k / ds at s_q: row k - 2, column q */
static const double ccm_b[NB * NQ] = {b_table};
static const double ccm_db[NB * NQ] = {db_table};

/* Everything one Newton iteration needs at one z. */
typedef struct {{
  double E;          /* energy */
  double g[NZ];      /* gradient */
  double H[NZ * NZ]; /* Hessian, lower triangle, column-major */
  double du[NU];     /* integral of K(gamma) gamma' ds */
  double J[NU * NZ]; /* d du / dz, column-major */
  int has_H;         /* whether H was evaluated (else only the rest) */
}} ccm_point;

static int ccm_finite(const double *v, int k) {{
  int i;
  for (i = 0; i < k; ++i) {{
    if (!isfinite(v[i])) return 0;
  }}
  return 1;
}}

static double ccm_max_abs(const double *v, int k) {{
  double m = 0.0;
  int i;
  for (i = 0; i < k; ++i) {{
    double a = fabs(v[i]);
    if (!(a <= m)) m = a; /* NaN counts as large */
  }}
  return m;
}}

/* Curve point gamma(s_q) and velocity gamma'(s_q) for interior coefficients z. */
static void ccm_curve(const double *z, const double *x, const double *xr, int q,
                      double *gam, double *v) {{
  int i, k;
  for (i = 0; i < NX; ++i) {{
    double dx = x[i] - xr[i];
    gam[i] = xr[i] + ccm_s[q] * dx;
    v[i] = dx;
  }}
  for (k = 0; k < NB; ++k) {{
    double b = ccm_b[k * NQ + q], db = ccm_db[k * NQ + q];
    for (i = 0; i < NX; ++i) {{
      gam[i] += z[i + NX * k] * b;
      v[i] += z[i + NX * k] * db;
    }}
  }}
}}

#define HW(i, j) ((i) >= (j) ? hw[(i) + (j) * NW] : hw[(j) + (i) * NW])

/* Assemble a ccm_point from the per-node kernel, which returns at
   w = (gamma, v): phi = v' M(gamma, r) v, its gradient and Hessian in w, K v
   and the Jacobian of K v in w. Returns 0 when every entry is finite. */
static int ccm_eval_point(const double *z, const double *x, const double *xr, const double *r,
                          ccm_point *P, int full) {{
  const casadi_real *arg[SZ_ARG];
  casadi_real *res[SZ_RES];
  casadi_int iw[SZ_IW];
  casadi_real w[SZ_W];
  double gam[NX], v[NX], phi, gw[NW], hw[NW * NW], kv[NU], dkv[NU * NW];
  int q, a, b, i;
  P->E = 0.0;
  for (a = 0; a < NZ; ++a) P->g[a] = 0.0;
  for (a = 0; a < NZ * NZ; ++a) P->H[a] = 0.0;
  for (i = 0; i < NU; ++i) P->du[i] = 0.0;
  for (a = 0; a < NU * NZ; ++a) P->J[a] = 0.0;
  arg[0] = gam; arg[1] = v; arg[2] = r;
  P->has_H = full;
  for (q = 0; q < NQ; ++q) {{
    double wq = ccm_w[q];
    ccm_curve(z, x, xr, q, gam, v);
    if (full) {{
      res[0] = &phi; res[1] = gw; res[2] = hw; res[3] = kv; res[4] = dkv;
      if ({f_point}(arg, res, iw, w, 0)) return 1;
    }} else {{
      res[0] = &phi; res[1] = gw; res[2] = kv; res[3] = dkv;
      if ({f_grad}(arg, res, iw, w, 0)) return 1;
    }}
    P->E += wq * phi;
    for (i = 0; i < NU; ++i) P->du[i] += wq * kv[i];
    for (a = 0; a < NZ; ++a) {{
      int ia = a % NX, ka = a / NX;
      double ba = wq * ccm_b[ka * NQ + q], dba = wq * ccm_db[ka * NQ + q];
      P->g[a] += ba * gw[ia] + dba * gw[NX + ia];
      for (i = 0; i < NU; ++i) {{
        P->J[i + a * NU] += ba * dkv[i + ia * NU] + dba * dkv[i + (NX + ia) * NU];
      }}
      for (b = 0; full && b <= a; ++b) {{
        int ib = b % NX, kb = b / NX;
        double bb = ccm_b[kb * NQ + q], dbb = ccm_db[kb * NQ + q];
        P->H[a + b * NZ] += ba * (bb * HW(ia, ib) + dbb * HW(ia, NX + ib))
                            + dba * (bb * HW(NX + ia, ib) + dbb * HW(NX + ia, NX + ib));
      }}
    }}
  }}
  if (!isfinite(P->E) || !ccm_finite(P->g, NZ) || (full && !ccm_finite(P->H, NZ * NZ))
      || !ccm_finite(P->du, NU) || !ccm_finite(P->J, NU * NZ)) return 1;
  return 0;
}}

/* Energy alone (line search). */
static int ccm_eval_energy(const double *z, const double *x, const double *xr,
                           const double *r, double *E) {{
  const casadi_real *arg[SZ_ARG];
  casadi_real *res[SZ_RES];
  casadi_int iw[SZ_IW];
  casadi_real w[SZ_W];
  double gam[NX], v[NX], phi;
  int q;
  *E = 0.0;
  arg[0] = gam; arg[1] = v; arg[2] = r;
  res[0] = &phi;
  for (q = 0; q < NQ; ++q) {{
    ccm_curve(z, x, xr, q, gam, v);
    if ({f_energy}(arg, res, iw, w, 0)) return 1;
    *E += ccm_w[q] * phi;
  }}
  return !isfinite(*E);
}}

/* Energy and du = integral K(gamma) gamma' ds (straight-line fallback). */
static int ccm_eval_control(const double *z, const double *x, const double *xr,
                            const double *r, double *E, double *du) {{
  const casadi_real *arg[SZ_ARG];
  casadi_real *res[SZ_RES];
  casadi_int iw[SZ_IW];
  casadi_real w[SZ_W];
  double gam[NX], v[NX], phi, kv[NU];
  int q, i;
  *E = 0.0;
  for (i = 0; i < NU; ++i) du[i] = 0.0;
  arg[0] = gam; arg[1] = v; arg[2] = r;
  res[0] = &phi; res[1] = kv;
  for (q = 0; q < NQ; ++q) {{
    ccm_curve(z, x, xr, q, gam, v);
    if ({f_control}(arg, res, iw, w, 0)) return 1;
    *E += ccm_w[q] * phi;
    for (i = 0; i < NU; ++i) du[i] += ccm_w[q] * kv[i];
  }}
  return !ccm_finite(du, NU);
}}

/* Cholesky of A + shift I (A: lower triangle, column-major); L row-major lower. */
static int ccm_cholesky(const double *A, double shift, double *L) {{
  int i, j, k;
  for (j = 0; j < NZ; ++j) {{
    double d = A[j + j * NZ] + shift;
    for (k = 0; k < j; ++k) d -= L[j * NZ + k] * L[j * NZ + k];
    if (!(d > 0.0)) return 0;
    d = sqrt(d);
    L[j * NZ + j] = d;
    for (i = j + 1; i < NZ; ++i) {{
      double s = A[i + j * NZ];
      for (k = 0; k < j; ++k) s -= L[i * NZ + k] * L[j * NZ + k];
      L[i * NZ + j] = s / d;
    }}
  }}
  return 1;
}}

/* Cholesky factor L of H + shift I with the smallest shift >= 0 (of a doubling
   sequence) that makes the matrix positive definite; shift = 0 when H is. */
static int ccm_factor(const double *H, double *L) {{
  double shift = 0.0, hmax = 0.0, dmin = 0.0, base;
  int i, k, t;
  for (i = 0; i < NZ; ++i) {{
    double d = H[i + i * NZ];
    if (i == 0 || d < dmin) dmin = d;
    for (k = i; k < NZ; ++k) {{
      double a = fabs(H[k + i * NZ]);
      if (a > hmax) hmax = a;
    }}
  }}
  base = 1e-10 * (1.0 + hmax);
  if (!(dmin > 0.0)) shift = base - dmin;
  for (t = 0; t < MAX_SHIFTS; ++t) {{
    if (ccm_cholesky(H, shift, L)) return 1;
    shift = (shift < base) ? base : 2.0 * shift;
  }}
  return 0;
}}

/* p = -(L L')^-1 g */
static int ccm_solve(const double *L, const double *g, double *p) {{
  int i, k;
  for (i = 0; i < NZ; ++i) {{ /* forward: L y = -g */
    double s = -g[i];
    for (k = 0; k < i; ++k) s -= L[i * NZ + k] * p[k];
    p[i] = s / L[i * NZ + i];
  }}
  for (i = NZ - 1; i >= 0; --i) {{ /* backward: L' p = y */
    double s = p[i];
    for (k = i + 1; k < NZ; ++k) s -= L[k * NZ + i] * p[k];
    p[i] = s / L[i * NZ + i];
  }}
  return ccm_finite(p, NZ);
}}

/* Newton from the straight line z = 0. On success (return 1) z is the geodesic
   and du its integrated feedback; on failure (0) du is the straight line's
   (when it could be evaluated, *line_ok = 1).
   A step is the exact Newton step when the Hessian was evaluated at z, else a
   chord step with the last factorised Hessian (taken once the steps are
   below CHORD_TOL, where that Hessian is accurate to O(CHORD_TOL)). The
   error left by a step p is estimated as |p| (|p| + |z - z_H|), z_H being where
   the Hessian was evaluated (quadratic convergence for a fresh Hessian,
   linear with a tiny rate for a chord step); below SOLUTION_TOL the step is
   taken without a further evaluation, du moving by J p to first order. */
static int ccm_geodesic(const double *x, const double *xr, const double *r, double *z,
                        double *E, double *du, int *line_ok, int *steps, int *evals) {{
  ccm_point P, T;
  double L[NZ * NZ], zH[NZ], p[NZ], zt[NZ], Et;
  int i, k, j;
  for (i = 0; i < NZ; ++i) z[i] = zH[i] = 0.0;
  *line_ok = 0;
  ++*evals;
  if (ccm_eval_point(z, x, xr, r, &P, 1)) return 0;
  *line_ok = 1;
  *E = P.E;
  for (i = 0; i < NU; ++i) du[i] = P.du[i];
  for (k = 0; k < MAX_NEWTON; ++k) {{
    double slope = 0.0, t = 1.0, pn, dist = 0.0;
    if (ccm_max_abs(P.g, NZ) <= GRAD_TOL) break;
    if (P.has_H) {{
      if (!ccm_factor(P.H, L)) return 0;
      for (i = 0; i < NZ; ++i) zH[i] = z[i];
    }}
    if (!ccm_solve(L, P.g, p)) return 0;
    ++*steps;
    for (i = 0; i < NZ; ++i) {{
      double d = fabs(z[i] - zH[i]);
      if (d > dist) dist = d;
      slope += P.g[i] * p[i];
    }}
    pn = ccm_max_abs(p, NZ);
    if (pn * (pn + dist) <= SOLUTION_TOL) {{
      for (i = 0; i < NZ; ++i) z[i] += p[i];
      for (i = 0; i < NU; ++i) {{
        for (j = 0; j < NZ; ++j) P.du[i] += P.J[i + j * NU] * p[j];
      }}
      P.E += 0.5 * slope; /* quadratic model E + g'p + p'Hp/2 with Hp = -g */
      break;
    }}
    for (i = 0; i < NZ; ++i) zt[i] = z[i] + p[i];
    ++*evals;
    if (!ccm_eval_point(zt, x, xr, r, &T, !(pn + dist <= CHORD_TOL))
        && T.E <= P.E + ARMIJO * slope + REL_ROUND * fabs(P.E)) {{
      for (i = 0; i < NZ; ++i) z[i] = zt[i];
      P = T;
      continue;
    }}
    for (j = 0; j < MAX_BACKTRACK; ++j) {{ /* halve the step until E decreases enough */
      t *= 0.5;
      for (i = 0; i < NZ; ++i) zt[i] = z[i] + t * p[i];
      ++*evals;
      if (!ccm_eval_energy(zt, x, xr, r, &Et)
          && Et <= P.E + ARMIJO * t * slope + REL_ROUND * fabs(P.E)) break;
    }}
    if (j == MAX_BACKTRACK) return 0;
    for (i = 0; i < NZ; ++i) z[i] = zt[i];
    ++*evals;
    if (ccm_eval_point(z, x, xr, r, &P, 1)) return 0;
  }}
  if (k == MAX_NEWTON) return 0;
  *E = P.E;
  for (i = 0; i < NU; ++i) du[i] = P.du[i];
  return 1;
}}

static double ccm_clip(double v, int i) {{
  if (!(v >= ccm_u_lo[i])) return ccm_u_lo[i];
  if (!(v <= ccm_u_hi[i])) return ccm_u_hi[i];
  return v;
}}

static void ccm_safe_input(const double *u_ref, double *u) {{
  int i;
  for (i = 0; i < NU; ++i) {{
    u[i] = isfinite(u_ref[i]) ? ccm_clip(u_ref[i], i) : 0.5 * (ccm_u_lo[i] + ccm_u_hi[i]);
  }}
}}

static int ccm_control_impl(const double *x, const double *x_ref, const double *u_ref,
                            const double *r_hat, double *u, double *energy,
                            int *newton_steps, int *evaluations, double *z,
                            double *u_raw) {{
  double E = 0.0, du[NU];
  int i, same = 1, line_ok = 0, code = CCM_OK;
  *energy = NAN;
  *newton_steps = 0;
  *evaluations = 0;
  for (i = 0; i < NZ; ++i) z[i] = 0.0;
  for (i = 0; i < NU; ++i) u_raw[i] = NAN;
  if (!ccm_finite(x, NX) || !ccm_finite(x_ref, NX) || !ccm_finite(u_ref, NU)
      || !ccm_finite(r_hat, NR)) {{
    ccm_safe_input(u_ref, u);
    return CCM_ERR_NONFINITE_INPUT;
  }}
  for (i = 0; i < NX; ++i) {{
    if (x[i] != x_ref[i]) same = 0;
  }}
  if (same) {{ /* the geodesic is the point x: gamma' = 0, u = u_ref exactly */
    for (i = 0; i < NU; ++i) {{
      u_raw[i] = u_ref[i];
      u[i] = ccm_clip(u_ref[i], i);
    }}
    *energy = 0.0;
    return CCM_OK;
  }}
  if (!ccm_geodesic(x, x_ref, r_hat, z, &E, du, &line_ok, newton_steps, evaluations)) {{
    code = CCM_ERR_NOT_CONVERGED;
    for (i = 0; i < NZ; ++i) z[i] = 0.0;
    if (!line_ok && ccm_eval_control(z, x, x_ref, r_hat, &E, du)) {{
      ccm_safe_input(u_ref, u);
      *energy = NAN;
      return CCM_ERR_NONFINITE_CONTROL;
    }}
  }}
  for (i = 0; i < NU; ++i) {{
    if (!isfinite(u_ref[i] + du[i])) {{
      ccm_safe_input(u_ref, u);
      *energy = NAN;
      return CCM_ERR_NONFINITE_CONTROL;
    }}
  }}
  for (i = 0; i < NU; ++i) {{
    u_raw[i] = u_ref[i] + du[i];
    u[i] = ccm_clip(u_raw[i], i);
  }}
  *energy = E;
  return code;
}}

int ccm_control(const double *x, const double *x_ref, const double *u_ref,
                const double *r_hat, double *u) {{
  double energy, z[NZ], u_raw[NU];
  int steps, evals;
  return ccm_control_impl(x, x_ref, u_ref, r_hat, u, &energy, &steps, &evals, z, u_raw);
}}

#ifdef CCM_WITH_DIAGNOSTICS
int ccm_control_diagnostics(const double *x, const double *x_ref, const double *u_ref,
                            const double *r_hat, double *u, double *energy,
                            int *newton_steps, int *evaluations, double *z,
                            double *u_unsaturated) {{
  return ccm_control_impl(x, x_ref, u_ref, r_hat, u, energy, newton_steps, evaluations, z,
                          u_unsaturated);
}}
#endif
"""

_FAST_TANH = """
/* tanh with libm's accuracy (relative error below 5e-16) at about half its cost:
   an odd Taylor polynomial for |x| < 1/8, (1 - e) / (1 + e) with e = exp(-2|x|)
   beyond. Replaces tanh in the CasADi kernels below. */
static double ccm_tanh(double x) {
  double a = fabs(x), x2, e, t;
  if (!(a >= 0.125)) { /* also NaN */
    x2 = x * x;
    t = 6404582.0 / 10854718875.0;
    t = t * x2 - 929569.0 / 638512875.0;
    t = t * x2 + 21844.0 / 6081075.0;
    t = t * x2 - 1382.0 / 155925.0;
    t = t * x2 + 62.0 / 2835.0;
    t = t * x2 - 17.0 / 315.0;
    t = t * x2 + 2.0 / 15.0;
    t = t * x2 - 1.0 / 3.0;
    return x + x * x2 * t;
  }
  e = exp(-2.0 * a);
  t = (1.0 - e) / (1.0 + e);
  return x < 0.0 ? -t : t;
}
#define tanh(x) ccm_tanh(x)
"""

_EXAMPLE = """\
/*
 * example_main.c -- demo of ccm_control for plant "{name}".
 *
 * Reads groups of {group} numbers from stdin,
 *   x[{n}] x_ref[{n}] u_ref[{m}] r_hat[{l}]
 * (whitespace separated; "nan", "inf" accepted), and prints for each group
 *   code u[0 .. {m_minus_1}]
 * Build: make   (or: cc -std=c99 -O2 -o example example_main.c ccm_controller.c -lm)
 * Try:   echo "{demo}" | ./example
 */
#include <stdio.h>

#include "ccm_controller.h"

int main(void) {{
  double in[2 * CCM_NX + CCM_NU + CCM_NR], u[CCM_NU];
  int i, code;
  for (;;) {{
    for (i = 0; i < 2 * CCM_NX + CCM_NU + CCM_NR; ++i) {{
      if (scanf("%lf", &in[i]) != 1) return i == 0 ? 0 : 1;
    }}
    code = ccm_control(in, in + CCM_NX, in + 2 * CCM_NX, in + 2 * CCM_NX + CCM_NU, u);
    printf("%d", code);
    for (i = 0; i < CCM_NU; ++i) printf(" %.17g", u[i]);
    printf("\\n");
  }}
}}
"""

_MAKEFILE = """\
# Builds the demo and a static and a shared library of ccm_control.
CC ?= cc
CFLAGS ?= {cflags}

all: example libccm_controller.a

example: example_main.c ccm_controller.c ccm_controller.h
\t$(CC) $(CFLAGS) -o $@ example_main.c ccm_controller.c -lm

ccm_controller.o: ccm_controller.c ccm_controller.h
\t$(CC) $(CFLAGS) -c -o $@ ccm_controller.c

libccm_controller.a: ccm_controller.o
\tar rcs $@ ccm_controller.o

libccm_controller.so: ccm_controller.c ccm_controller.h
\t$(CC) $(CFLAGS) -fPIC -shared -o $@ ccm_controller.c -lm

clean:
\trm -f example ccm_controller.o libccm_controller.a libccm_controller.so

.PHONY: all clean
"""


def _node_kernels(metric: ca.Function, n: int, l: int) -> tuple[list[ca.Function], str]:
    """Per-quadrature-node kernels of ``phi = vᵀ M(gamma, r) v`` and their C code.

    ``ccm_k_node_point(gamma, v, r) -> (phi, ∇_w phi, tril ∇²_w phi, K v,
    ∂(K v)/∂w)`` with ``w = (gamma, v)``, ``ccm_k_node_energy -> phi`` and
    ``ccm_k_node_control -> (phi, K v)``. Generating one node and looping over
    the nodes in C keeps the code ``Q`` times smaller than inlining the whole
    energy, and as fast.
    """
    gam, v, r = ca.SX.sym("gamma", n), ca.SX.sym("v", n), ca.SX.sym("r", l)
    M, K = metric(gam, r)
    M, K = ca.SX(M), ca.SX(K)
    Ms = 0.5 * (M + M.T)
    Mv = ca.mtimes(Ms, v)
    phi = ca.dot(v, Mv)
    h_gg, g_g = ca.hessian(phi, gam)
    h_vg = 2 * ca.jacobian(Mv, gam)  # d²phi / dv_i dgamma_j
    hess = ca.vertcat(ca.horzcat(h_gg, h_vg.T), ca.horzcat(h_vg, 2 * Ms))
    grad = ca.vertcat(g_g, 2 * Mv)
    kv = ca.mtimes(K, v)
    dkv = ca.horzcat(ca.jacobian(kv, gam), K)
    args, names = [gam, v, r], ["gamma", "v", "r"]
    opts = {"cse": True}
    # the gradient kernel takes d phi / d gamma by forward mode, sharing the
    # tangents with d(K v) / d gamma (cheaper than reverse mode here)
    eye = ca.DM.eye(n)
    g_fwd = ca.vertcat(*[ca.jtimes(phi, gam, eye[:, i]) for i in range(n)])
    funs = [
        ca.Function("ccm_k_node_point", args,
                    [phi, ca.densify(grad), ca.densify(ca.tril(hess)), ca.densify(kv),
                     ca.densify(dkv)], names, ["phi", "grad", "hess", "Kv", "dKv"], opts),
        ca.Function("ccm_k_node_gradient", args,
                    [phi, ca.densify(ca.vertcat(g_fwd, 2 * Mv)), ca.densify(kv),
                     ca.densify(dkv)], names, ["phi", "grad", "Kv", "dKv"], opts),
        ca.Function("ccm_k_node_energy", args, [phi], names, ["phi"], opts),
        ca.Function("ccm_k_node_control", args, [phi, ca.densify(ca.mtimes(K, v))], names,
                    ["phi", "Kv"], opts),
    ]
    gen = ca.CodeGenerator("ccm_controller.c", {
        "with_header": False, "with_export": False, "prefix": "ccm_k_", "casadi_int": "int",
        "indent": 2})
    for fun in funs:
        gen.add(fun)
    return funs, gen.dump()


def generate_sources(model: Model, metric: ca.Function,
                     settings: ExportSettings | GeodesicSettings | None = None) -> dict:
    """The text of the four generated files, by file name.

    Parameters
    ----------
    model : Model
        The plant (sizes and input box).
    metric : casadi.Function
        ``(x, r) -> (M, K)``, as for :class:`~ccm_casadi.geodesic.GeodesicController`.
    settings : ExportSettings or GeodesicSettings, optional
        Export settings (a bare ``GeodesicSettings`` is wrapped with defaults).

    Returns
    -------
    dict
        ``{"ccm_controller.h": str, "ccm_controller.c": str, "example_main.c": str,
        "Makefile": str}``.
    """
    settings = _export_settings(settings)
    geo = settings.geodesic
    controller = GeodesicController(model, metric, geo)
    n, m, l, nz = model.n, model.m, model.l, controller.n_interior
    if metric.is_a("MXFunction"):
        metric = metric.expand()
    funs, kernel_code = _node_kernels(metric, n, l)
    box = ", ".join(f"u{i + 1} in [{lo:g}, {hi:g}]" for i, (lo, hi) in
                    enumerate(model.input_box))
    header = _HEADER.format(name=model.name, n=n, m=m, l=l, nz=nz, degree=geo.degree,
                            nodes=geo.nodes, quadrature=geo.quadrature, box=box,
                            max_newton=settings.max_newton_steps)
    sizes = {k: max(1, max(int(getattr(f, k)()) for f in funs))
             for k in ("sz_arg", "sz_res", "sz_iw", "sz_w")}
    driver = _DRIVER.format(
        n=n, m=m, l=l, nz=nz, nq=controller.nodes.size, nb=geo.degree - 1,
        s_nodes=_c_array(controller.nodes), w_nodes=_c_array(controller.weights),
        b_table=_c_array(controller.basis), db_table=_c_array(controller.basis_derivative),
        max_newton=int(settings.max_newton_steps),
        max_backtracks=int(settings.max_backtracks), solution_tol=_c_double(settings.solution_tol),
        chord_tol=_c_double(settings.chord_tol),
        grad_tol=_c_double(settings.grad_tol), armijo=_c_double(settings.armijo),
        u_lo=_c_array(model.input_box[:, 0]), u_hi=_c_array(model.input_box[:, 1]),
        f_point=funs[0].name(), f_grad=funs[1].name(), f_energy=funs[2].name(),
        f_control=funs[3].name(), **sizes)
    source = ("/* ccm_controller.c -- generated by ccm_casadi.export_c for plant "
              f"\"{model.name}\"; see ccm_controller.h. */\n"
              "#include <math.h>\n\n#include \"ccm_controller.h\"\n"
              + (_FAST_TANH if settings.fast_tanh else "") + "\n"
              "/* ======================================================================\n"
              " * Kernels generated by casadi.CodeGenerator (CasADi "
              f"{ca.__version__}).\n"
              " * ====================================================================== */\n"
              + kernel_code + driver)
    demo_point = np.concatenate([model.state_box.mean(axis=1), model.state_box.mean(axis=1)
                                 + 0.1 * np.diff(model.state_box, axis=1).ravel(),
                                 model.input_box.mean(axis=1), model.parameter_box.mean(axis=1)])
    example = _EXAMPLE.format(name=model.name, n=n, m=m, l=l, group=2 * n + m + l,
                              m_minus_1=m - 1, demo=" ".join(f"{v:g}" for v in demo_point))
    return {"ccm_controller.h": header, "ccm_controller.c": source,
            "example_main.c": example, "Makefile": _MAKEFILE.format(cflags=settings.cflags)}


def export_controller(model: Model, metric: ca.Function,
                      settings: ExportSettings | GeodesicSettings | None,
                      out_dir) -> ExportedController:
    """Write the C controller, its header, a demo and a Makefile into ``out_dir``.

    Parameters
    ----------
    model : Model
        The plant (sizes and input box).
    metric : casadi.Function
        ``(x (n x 1), r (l x 1)) -> (M (n x n), K (m x n))``.
    settings : ExportSettings or GeodesicSettings or None
        Export settings; a ``GeodesicSettings`` is wrapped with default Newton
        settings, ``None`` means all defaults.
    out_dir : str or Path
        Output folder, created if missing; existing files of the same names are
        overwritten.

    Returns
    -------
    ExportedController
        Paths of the written files.
    """
    sources = generate_sources(model, metric, settings)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name, text in sources.items():
        (out / name).write_text(text)
    return ExportedController(directory=out, source=out / "ccm_controller.c",
                              header=out / "ccm_controller.h",
                              example=out / "example_main.c", makefile=out / "Makefile")


def build_shared_library(exported: ExportedController, library=None, cc: str = "cc",
                         cflags=("-std=c99", "-O2"), diagnostics: bool = True) -> Path:
    """Compile the generated controller into a shared library (for ``ctypes``).

    Parameters
    ----------
    exported : ExportedController
        Paths returned by :func:`export_controller`.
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
    RuntimeError
        If the compiler is missing or fails (its messages are in the error).
    """
    library = Path(library) if library is not None else exported.directory / "libccm_controller.so"
    if shutil.which(cc) is None:
        raise RuntimeError(f"C compiler {cc!r} not found")
    cmd = [cc, *cflags, "-fPIC", "-shared", *(["-DCCM_WITH_DIAGNOSTICS"] if diagnostics else []),
           "-o", str(library), str(exported.source), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr}")
    return library


@dataclass(frozen=True)
class CControlResult:
    """Outcome of one call of the compiled controller.

    Parameters
    ----------
    code : int
        Return code of ``ccm_control`` (see :data:`RETURN_CODES`).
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


class CController:
    """The compiled ``ccm_control`` called through ``ctypes``.

    Parameters
    ----------
    library : str or Path
        Shared library built by :func:`build_shared_library`.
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
        Whether the geodesic was replaced (return code 2 or 3).
    code : int
        Return code of ``ccm_control`` (see :data:`RETURN_CODES`).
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
            Export settings (see :func:`export_controller`).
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
        settings = _export_settings(settings)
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
            fallback=res.code in (RETURN_CODES["CCM_ERR_NOT_CONVERGED"],
                                  RETURN_CODES["CCM_ERR_NONFINITE_CONTROL"]),
            code=res.code, newton_steps=res.newton_steps, interior=res.interior)


def _export_settings(settings) -> ExportSettings:
    if settings is None:
        return ExportSettings()
    if isinstance(settings, GeodesicSettings):
        return ExportSettings(geodesic=settings)
    if isinstance(settings, ExportSettings):
        return settings
    raise TypeError(f"settings must be ExportSettings or GeodesicSettings, got {type(settings)}")


def main(argv=None) -> int:
    """Command line: ``python -m ccm_casadi.export_c SCENARIO --out DIR``.

    ``SCENARIO`` is a name (``problems/NAME.toml``) or a ``.toml`` path; the
    plant comes from the scenario and the metric defaults to
    ``reports/NAME/metric.casadi``, written by ``python -m ccm_casadi.run NAME``.
    Without a scenario, ``--model`` and ``--metric`` give the two directly.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit status: 0 on success, 2 on invalid input (unknown scenario, missing
        or unreadable metric, invalid settings), with a one-line message.
    """
    parser = argparse.ArgumentParser(
        prog="python -m ccm_casadi.export_c",
        description="Generate the geodesic controller as plain C99 (ccm_controller.c/.h, "
                    "example_main.c, Makefile) for a scenario's trained metric.")
    parser.add_argument("scenario", nargs="?", default=None,
                        help="a scenario name (problems/NAME.toml) or a .toml path; gives the "
                             "plant and the default metric reports/NAME/metric.casadi")
    parser.add_argument("--out", required=True, help="output folder (created if missing)")
    parser.add_argument("--metric", default=None,
                        help="metric (x, r) -> (M, K) saved with casadi.Function.save "
                             "(default with a scenario: reports/NAME/metric.casadi; "
                             "required without one)")
    parser.add_argument("--model", default=None,
                        help="plant model file, for the form without a scenario "
                             "(default: problems/cstr.py)")
    parser.add_argument("--degree", type=int, default=GeodesicSettings.degree,
                        help="Chebyshev degree of the geodesic "
                             f"(default: {GeodesicSettings.degree})")
    parser.add_argument("--nodes", type=int, default=GeodesicSettings.nodes,
                        help=f"quadrature nodes (default: {GeodesicSettings.nodes})")
    parser.add_argument("--quadrature", default=GeodesicSettings.quadrature,
                        choices=["gauss-legendre", "clenshaw-curtis"],
                        help=f"quadrature rule (default: {GeodesicSettings.quadrature})")
    parser.add_argument("--max-newton-steps", type=int, default=ExportSettings.max_newton_steps,
                        help="cap on the Newton iterations of one solve; reaching it returns "
                             "code 2 with the straight-line control "
                             f"(default: {ExportSettings.max_newton_steps})")
    parser.add_argument("--libm-tanh", action="store_true",
                        help="use libm's tanh in the kernels instead of the built-in faster "
                             "one of the same accuracy")
    args = parser.parse_args(argv)
    try:
        if args.scenario is not None:
            from .run import resolve_scenario  # lazy: run imports this module
            from .scenario import load_scenario

            if args.model is not None:
                raise ScenarioError("give the plant either by SCENARIO or by --model, not both")
            scenario = load_scenario(resolve_scenario(args.scenario))
            model = scenario.model
            if args.metric is None:
                metric_path = Path("reports") / scenario.name / "metric.casadi"
                if not metric_path.is_file():
                    raise ScenarioError(f"no trained metric {metric_path}: run "
                                        f"`python -m ccm_casadi.run {args.scenario}` first "
                                        "(or pass --metric)")
            else:
                metric_path = Path(args.metric)
        else:
            if args.metric is None:
                raise ScenarioError("give a SCENARIO, or --metric path/to/metric.casadi "
                                    "(and --model)")
            model = load_model(args.model if args.model is not None else "problems/cstr.py")
            metric_path = Path(args.metric)
        if not metric_path.is_file():
            raise ScenarioError(f"metric file {metric_path} does not exist")
        try:
            metric = ca.Function.load(str(metric_path))
        except Exception as exc:
            first = str(exc).strip().splitlines()[:1] or [type(exc).__name__]
            raise ScenarioError(f"cannot load metric {metric_path}: {first[0]}") from exc
        settings = ExportSettings(
            geodesic=GeodesicSettings(degree=args.degree, nodes=args.nodes,
                                      quadrature=args.quadrature),
            max_newton_steps=args.max_newton_steps, fast_tanh=not args.libm_tanh)
        paths = export_controller(model, metric, settings, args.out)
    except (CcmError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {paths.source}, {paths.header}, {paths.example}, {paths.makefile}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
