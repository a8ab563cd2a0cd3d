"""Time per control step: the exported C controller against the Python/CasADi one.

:func:`benchmark_controller` draws one set of random points ``(x, x*, u*, r̂)``
in the model's boxes (with ``near``, ``x`` within ``±near`` of ``x*``, as in a
closed loop that tracks its reference) and measures, in one call,

* the C controller called in a tight C loop (a generated timing harness,
  ``clock_gettime`` around each call, after a warm-up pass),
* the same library called through ``ctypes``,
* :class:`ccm_casadi.geodesic.GeodesicController` (IPOPT geodesic, warm-started
  from the previous point as in the closed loop).

It returns ``c_step_us_median``, ``c_step_us_p99``, ``ctypes_step_us_median``,
``python_step_ms_median``, ``python_step_ms_p99`` and ``speedup`` (Python
median over C-loop median), plus context. Targets (issue 5): at most 20 µs
median in the C loop, at least 100x faster than Python. ``python -m
ccm_casadi.run`` calls it for its report; ``benchmarks/bench_controller.py`` is
its command line. It needs a C compiler (``cc``).
"""

from __future__ import annotations

import platform
import shlex
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from .codegen import CController, ExportSettings, build_shared_library, export_controller
from .codegen.sources import fill_template
from .geodesic import GeodesicController, GeodesicSettings

__all__ = ["benchmark_controller", "sample_points", "time_c_loop"]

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
    src.write_text(fill_template("timing_harness.c.in", npts=len(points), rounds=rounds,
                                 points=body))
    exe = workdir / "bench_main"
    subprocess.run(["cc", *cflags, "-I", str(exported.directory), "-o", str(exe), str(src),
                    str(exported.source), "-lm"], check=True, capture_output=True, text=True)
    out = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout.split("\n")
    codes = int(out[0].split()[0])
    return np.array([float(v) for v in out[1:] if v.strip()]), codes



def _time_ctypes(exported, model, rows, cflags, workdir: Path) -> np.ndarray:
    """Per-call times (µs) of the library called through ctypes, after 200 warm-up calls."""
    lib = build_shared_library(exported, workdir / "libplain.so", cflags=cflags,
                               diagnostics=False)
    plain = CController(lib, model)
    for r in rows[:200]:  # warm-up
        plain.control(*r)
    times = []
    for r in rows:
        t0 = time.perf_counter_ns()
        plain.control(*r)
        times.append((time.perf_counter_ns() - t0) * 1e-3)
    return np.array(times)


def _time_python(model, metric, geo, rows, c_results):
    """Per-call times (ms) of the Python controller, its largest difference to C, fallbacks."""
    python = GeodesicController(model, metric, geo)
    times, agreement, fallbacks = [], 0.0, 0
    for r, c_res in zip(rows, c_results, strict=False):
        t0 = time.perf_counter_ns()
        res = python.control(*r)
        times.append((time.perf_counter_ns() - t0) * 1e-6)
        fallbacks += res.fallback
        agreement = max(agreement, float(np.abs(res.u - c_res.u).max()))
    return np.array(times), agreement, int(fallbacks)


def benchmark_controller(model, metric=None, points: int = 2000, python_points: int = 400,
                         rounds: int = 5, cflags: str = "-std=c99 -O2", seed: int = 0,
                         near: float | None = None, metric_name: str | None = None) -> dict:
    """Time the exported C controller (C loop, ctypes) and the Python one on the same points.

    Parameters
    ----------
    model : Model
        The plant.
    metric : casadi.Function, optional
        The metric ``(x, r) -> (M, K)``; default: a random tanh MLP of the
        trained network's shape (seed 1).
    points : int
        Points for the C loop and ctypes.
    python_points : int
        Points (a prefix of the same set) for the Python controller.
    rounds : int
        Timed passes in the C loop.
    cflags : str
        C compiler flags (split as a shell would).
    seed : int
        Seed of the points.
    near : float, optional
        Draw ``x`` within ``±near`` of ``x*`` (default: anywhere in the box).
    metric_name : str, optional
        How the summary names the metric (default: ``"given"``, or the random
        MLP's description).

    Returns
    -------
    dict
        The timings and their context (see the module docstring); JSON-ready.

    Raises
    ------
    subprocess.CalledProcessError
        If the timing harness does not compile or run.
    """
    from .geodesic import random_mlp_metric

    if metric is None:
        metric = random_mlp_metric(model.n, model.m, model.l, seed=1)
        metric_name = metric_name or "random tanh MLP 3x15 (seed 1)"
    geo = GeodesicSettings()
    pts = sample_points(model, points, seed, near)
    n, m = model.n, model.m
    rows = [np.split(p, np.cumsum([n, n, m])) for p in pts]
    flags = shlex.split(cflags)
    with tempfile.TemporaryDirectory(prefix="ccm_bench_") as tmp:
        tmp = Path(tmp)
        exported = export_controller(model, metric, ExportSettings(geodesic=geo), tmp / "c")
        c_times, c_bad = time_c_loop(exported, pts, rounds, flags, tmp)
        ct_times = _time_ctypes(exported, model, rows, flags, tmp)
        diag = CController(build_shared_library(exported, tmp / "libdiag.so", cflags=flags),
                           model, n_interior=n * (geo.degree - 1))
        c_results = [diag.control(*r) for r in rows]
    py_times, agreement, fallbacks = _time_python(model, metric, geo, rows[:python_points],
                                                  c_results)
    steps = np.array([c.newton_steps for c in c_results])
    evals = np.array([c.evaluations for c in c_results])
    return {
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
        "python_fallbacks": fallbacks,
        "newton_steps_median": float(np.median(steps)),
        "newton_steps_max": int(steps.max()),
        "kernel_evaluations_median": float(np.median(evals)),
        "points": int(points),
        "points_near_reference": near,
        "python_points": int(len(py_times)),
        "c_rounds": int(rounds),
        "cflags": cflags,
        "degree": geo.degree,
        "nodes": geo.nodes,
        "quadrature": geo.quadrature,
        "model": model.name,
        "metric": metric_name or "given",
        "machine": platform.machine(),
        "python": platform.python_version(),
        "casadi": ca.__version__,
    }
