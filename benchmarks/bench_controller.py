"""Time per control step: exported C controller vs the Python/CasADi (IPOPT) one.

Usage::

    python benchmarks/bench_controller.py OUT.json [--metric metric.casadi]
        [--model problems/cstr.py] [--points 2000] [--python-points 400]
        [--rounds 5] [--cflags "-std=c99 -O2"] [--near 0.1]

A command line over :func:`ccm_casadi.benchmark.benchmark_controller` (see
that module for what is measured): it prints a summary and writes the JSON
with ``c_step_us_median``, ``c_step_us_p99``, ``ctypes_step_us_median``,
``python_step_ms_median``, ``python_step_ms_p99`` and ``speedup``, plus
context. Without ``--metric`` a random tanh MLP of the trained network's shape
is used; without ``--model``, the CSTR shipped with the package.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ccm_casadi import storage
from ccm_casadi.benchmark import benchmark_controller
from ccm_casadi.codegen import load_metric
from ccm_casadi.errors import command_status
from ccm_casadi.model import load_model
from ccm_casadi.scenario import bundled_problems


def _print(summary: dict, path: str) -> None:
    print(f"C loop : median {summary['c_step_us_median']:.2f} us, "
          f"p99 {summary['c_step_us_p99']:.2f} us ({summary['cflags']})")
    print(f"ctypes : median {summary['ctypes_step_us_median']:.2f} us, "
          f"p99 {summary['ctypes_step_us_p99']:.2f} us")
    print(f"Python : median {summary['python_step_ms_median']:.3f} ms, "
          f"p99 {summary['python_step_ms_p99']:.3f} ms (IPOPT)")
    print(f"speedup: {summary['speedup']:.0f}x; Newton steps median "
          f"{summary['newton_steps_median']:.0f}, max {summary['newton_steps_max']}; "
          f"max |u_C - u_Python| = {summary['max_abs_u_difference_c_vs_python']:.1e}")
    print(f"wrote {path}")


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
    parser.add_argument("--model", default=None,
                        help="plant file (default: the bundled problems/cstr.py)")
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
    for name in ("points", "python_points", "rounds"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1, got "
                         f"{getattr(args, name)}")
    if args.near is not None and not args.near > 0:   # NaN too
        parser.error(f"--near must be a positive number, got {args.near}")
    storage.check_replaceable(args.json, keys=("c_step_us_median", "speedup"))
    model = load_model(args.model or bundled_problems() / "cstr.py")
    metric = load_metric(args.metric, model) if args.metric else None
    summary = benchmark_controller(model, metric, points=args.points,
                                   python_points=args.python_points, rounds=args.rounds,
                                   cflags=args.cflags, seed=args.seed, near=args.near,
                                   metric_name=args.metric)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    storage.write_json(args.json, summary, indent=2)
    _print(summary, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(command_status(main))
