"""Time per control step: exported C controller vs the Python/CasADi (IPOPT) one.

Usage::

    python benchmarks/bench_controller.py OUT.json [--metric metric.casadi]
        [--model problems/cstr.py] [--points 2000] [--python-points 400]
        [--rounds 5] [--cflags "-std=c99 -O2"] [--near 0.1]

On one set of random points ``(x, x*, u*, r̂)`` drawn in the model's boxes
(with ``--near h``, ``x`` within ``±h`` of ``x*``, as in a closed loop that
tracks its reference) it measures, in one run,

* the C controller called in a tight C loop (a generated timing harness,
  ``clock_gettime`` around each call, after a warm-up pass),
* the same library called through ``ctypes``,
* :class:`ccm_casadi.geodesic.GeodesicController` (IPOPT geodesic, warm-started
  from the previous point as in the closed loop),

prints a summary and writes JSON with ``c_step_us_median``, ``c_step_us_p99``,
``ctypes_step_us_median``, ``python_step_ms_median``, ``python_step_ms_p99`` and
``speedup`` (Python median over C-loop median), plus context. Without
``--metric`` a random tanh MLP of the trained network's shape is used.
Targets (issue 5): at most 20 µs median in the C loop, at least 100x faster
than Python.
"""

from __future__ import annotations

import argparse
import json
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from ccm_casadi.codegen import (
    CController,
    ExportSettings,
    build_shared_library,
    export_controller,
)
from ccm_casadi.geodesic import GeodesicController, GeodesicSettings, random_mlp_metric
from ccm_casadi.model import load_model

ROOT = Path(__file__).resolve().parents[1]

_HARNESS = """\
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>

#include "ccm_controller.h"

#define NPTS {npts}
#define ROUNDS {rounds}
#define W (2 * CCM_NX + CCM_NU + CCM_NR)

static const double points[NPTS * W] = {{
{points}
}};
static double elapsed[NPTS * ROUNDS];

int main(void) {{
  double u[CCM_NU], sink = 0.0;
  struct timespec t0, t1;
  int i, r, codes = 0;
  for (i = 0; i < NPTS; ++i) {{ /* warm-up */
    const double *p = points + i * W;
    codes += ccm_control(p, p + CCM_NX, p + 2 * CCM_NX, p + 2 * CCM_NX + CCM_NU, u) != 0;
    sink += u[0];
  }}
  for (r = 0; r < ROUNDS; ++r) {{
    for (i = 0; i < NPTS; ++i) {{
      const double *p = points + i * W;
      clock_gettime(CLOCK_MONOTONIC, &t0);
      ccm_control(p, p + CCM_NX, p + 2 * CCM_NX, p + 2 * CCM_NX + CCM_NU, u);
      clock_gettime(CLOCK_MONOTONIC, &t1);
      sink += u[0];
      elapsed[r * NPTS + i] = 1e6 * (double)(t1.tv_sec - t0.tv_sec)
                              + 1e-3 * (double)(t1.tv_nsec - t0.tv_nsec);
    }}
  }}
  printf("%d %.17g\\n", codes, sink);
  for (i = 0; i < NPTS * ROUNDS; ++i) printf("%.4f\\n", elapsed[i]);
  return 0;
}}
"""


def sample_points(model, count: int, seed: int, near: float | None = None) -> np.ndarray:
    """Random ``(x, x*, u*, r̂)`` rows uniformly in the model's boxes.

    Parameters
    ----------
    model : Model
        The plant.
    count : int
        Number of rows.
    seed : int
        Random seed.
    near : float, optional
        If given, ``x = x* + U(-near, near)`` componentwise instead of uniform in
        the state box.

    Returns
    -------
    numpy.ndarray, shape (count, 2 n + m + l)
        The points.
    """
    rng = np.random.default_rng(seed)
    boxes = [model.state_box, model.state_box, model.input_box, model.parameter_box]
    points = np.hstack([rng.uniform(b[:, 0], b[:, 1], (count, b.shape[0])) for b in boxes])
    if near is not None:
        n = model.n
        points[:, :n] = points[:, n:2 * n] + rng.uniform(-near, near, (count, n))
    return points


def time_c_loop(exported, points: np.ndarray, rounds: int, cflags: list[str],
                workdir: Path) -> tuple[np.ndarray, int]:
    """Per-call times of ``ccm_control`` in a generated C loop.

    Parameters
    ----------
    exported : ExportedController
        The generated controller.
    points : numpy.ndarray, shape (N, 2 n + m + l)
        Inputs, one call per row and round.
    rounds : int
        Passes over the points (after one warm-up pass).
    cflags : list of str
        Compiler flags.
    workdir : Path
        Folder for the harness and its executable.

    Returns
    -------
    times_us : numpy.ndarray
        Time of every timed call, in microseconds.
    nonzero_codes : int
        Number of warm-up calls with a non-zero return code.
    """
    body = ",\n".join(", ".join(repr(float(v)) for v in row) for row in points)
    src = workdir / "bench_main.c"
    src.write_text(_HARNESS.format(npts=len(points), rounds=rounds, points=body))
    exe = workdir / "bench_main"
    subprocess.run(["cc", *cflags, "-I", str(exported.directory), "-o", str(exe), str(src),
                    str(exported.source), "-lm"], check=True, capture_output=True, text=True)
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout.split("\n")
    codes = int(out[0].split()[0])
    return np.array([float(v) for v in out[1:] if v.strip()]), codes


def main(argv=None) -> int:
    """Run the benchmark.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit status.
    """
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("json", help="output JSON file")
    parser.add_argument("--model", default=str(ROOT / "problems" / "cstr.py"))
    parser.add_argument("--metric", default=None, help="metric saved with Function.save")
    parser.add_argument("--points", type=int, default=2000, help="points for C and ctypes")
    parser.add_argument("--python-points", type=int, default=400,
                        help="points (a prefix of the same set) for the Python controller")
    parser.add_argument("--rounds", type=int, default=5, help="timed passes in the C loop")
    parser.add_argument("--cflags", default="-std=c99 -O2", help="C compiler flags")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--near", type=float, default=None,
                        help="draw x within +-NEAR of x* (default: anywhere in the box)")
    args = parser.parse_args(argv)

    model = load_model(args.model)
    if args.metric:
        metric, metric_name = ca.Function.load(args.metric), args.metric
    else:
        metric = random_mlp_metric(model.n, model.m, model.l, seed=1)
        metric_name = "random tanh MLP 3x15 (seed 1)"
    geo = GeodesicSettings()
    settings = ExportSettings(geodesic=geo)
    points = sample_points(model, args.points, args.seed, args.near)
    n, m = model.n, model.m
    split = np.cumsum([n, n, m])
    cflags = shlex.split(args.cflags)

    with tempfile.TemporaryDirectory(prefix="ccm_bench_") as tmp:
        tmp = Path(tmp)
        exported = export_controller(model, metric, settings, tmp / "c")
        c_times, c_bad = time_c_loop(exported, points, args.rounds, cflags, tmp)

        lib = build_shared_library(exported, tmp / "libplain.so", cflags=cflags,
                                   diagnostics=False)
        plain = CController(lib, model)
        rows = [np.split(p, split) for p in points]
        for r in rows[:200]:  # warm-up
            plain.control(*r)
        ct_times = []
        for r in rows:
            t0 = time.perf_counter_ns()
            plain.control(*r)
            ct_times.append((time.perf_counter_ns() - t0) * 1e-3)
        ct_times = np.array(ct_times)

        diag = CController(build_shared_library(exported, tmp / "libdiag.so", cflags=cflags),
                           model, n_interior=n * (geo.degree - 1))
        c_results = [diag.control(*r) for r in rows]

    python = GeodesicController(model, metric, geo)
    py_times, agreement, fallbacks = [], 0.0, 0
    for r, c_res in zip(rows[:args.python_points], c_results, strict=False):
        t0 = time.perf_counter_ns()
        res = python.control(*r)
        py_times.append((time.perf_counter_ns() - t0) * 1e-6)
        fallbacks += res.fallback
        agreement = max(agreement, float(np.abs(res.u - c_res.u).max()))
    py_times = np.array(py_times)

    steps = np.array([c.newton_steps for c in c_results])
    evals = np.array([c.evaluations for c in c_results])
    summary = {
        "c_step_us_median": float(np.median(c_times)),
        "c_step_us_p99": float(np.percentile(c_times, 99)),
        "ctypes_step_us_median": float(np.median(ct_times)),
        "ctypes_step_us_p99": float(np.percentile(ct_times, 99)),
        "python_step_ms_median": float(np.median(py_times)),
        "python_step_ms_p99": float(np.percentile(py_times, 99)),
        "speedup": float(np.median(py_times) * 1e3 / np.median(c_times)),
        "target_c_us_median": 20.0,
        "target_speedup": 100.0,
        "max_abs_u_difference_c_vs_python": agreement,
        "c_nonzero_return_codes": int(c_bad + sum(c.code != 0 for c in c_results)),
        "python_fallbacks": int(fallbacks),
        "newton_steps_median": float(np.median(steps)),
        "newton_steps_max": int(steps.max()),
        "kernel_evaluations_median": float(np.median(evals)),
        "points": int(args.points),
        "points_near_reference": args.near,
        "python_points": int(len(py_times)),
        "c_rounds": int(args.rounds),
        "cflags": args.cflags,
        "degree": geo.degree,
        "nodes": geo.nodes,
        "quadrature": geo.quadrature,
        "model": model.name,
        "metric": metric_name,
        "machine": platform.machine(),
        "python": platform.python_version(),
        "casadi": ca.__version__,
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    print(f"C loop : median {summary['c_step_us_median']:.2f} us, "
          f"p99 {summary['c_step_us_p99']:.2f} us ({args.cflags})")
    print(f"ctypes : median {summary['ctypes_step_us_median']:.2f} us, "
          f"p99 {summary['ctypes_step_us_p99']:.2f} us")
    print(f"Python : median {summary['python_step_ms_median']:.3f} ms, "
          f"p99 {summary['python_step_ms_p99']:.3f} ms (IPOPT)")
    print(f"speedup: {summary['speedup']:.0f}x; Newton steps median "
          f"{summary['newton_steps_median']:.0f}, max {summary['newton_steps_max']}; "
          f"max |u_C - u_Python| = {agreement:.1e}")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
