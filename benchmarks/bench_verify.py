"""Benchmark of the verifier: boxes per second, and cost as the target approaches the minimum.

Run from the repository root::

    python benchmarks/bench_verify.py reports/paper_example [--workers 2] [--scheduler ADDR]

It loads the pair saved in the report folder (``weights.npz``), finds the
worst rate ``β*`` with the falsifier, then runs one best-first branch and bound
per domain (nominal, and robust with ``--robust``) until it proves
``β* − tol`` or spends its budget. Best first splits only boxes whose bound is
the lowest, so the moment the proved bound first reaches ``β* − δ`` is what a
search for that target alone costs: the table gives, for decreasing ``δ``, the
boxes and seconds at which each level was first proved (read off the run's
history), and the boxes per second. It writes ``bench_verify.md`` and
``bench_verify.json`` into ``reports/benchmarks/NAME/``, all measured in this
run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from ccm_casadi import storage
from ccm_casadi.engine import dask_client
from ccm_casadi.falsify import Falsifier
from ccm_casadi.model import load_model
from ccm_casadi.network import MetricNetwork
from ccm_casadi.verify import rate_problem, verify


def _pair(folder: Path):
    with np.load(folder / "weights.npz", allow_pickle=False) as z:
        weights = np.array(z["weights"])
        sizes = [int(v) for v in z["sizes"]]
        m_floor = float(z["m_floor"])
    model = load_model(Path(__file__).resolve().parents[1] / "problems" / "cstr.py")
    network = MetricNetwork.for_model(model, hidden_layers=sizes[1:-1], m_floor=m_floor)
    return model, network, weights


def _run(problem, model, metric, deltas, robust, client, budget, tol):
    D = problem.domain_box
    starts = np.random.default_rng(0).uniform(D[:, 0], D[:, 1], (64, D.shape[0]))
    found = Falsifier(model, metric, robust=robust).search(starts, problem)
    worst = found.worst_rate
    t0 = time.perf_counter()
    res = verify(problem, tol=tol, max_boxes=budget, client=client,
                 upper=(worst, found.points[0]) if found.rates.size else None)
    seconds = time.perf_counter() - t0
    rows = []
    for delta in deltas:
        level = res.falsified_worst - delta
        first = next((h for h in res.history if h["verified_beta"] >= level), None)
        rows.append({"domain": "robust" if robust else "nominal",
                     "falsified_worst": res.falsified_worst, "delta": delta, "level": level,
                     "proved": first is not None,
                     "boxes": first["boxes"] if first else None,
                     "seconds": first["seconds"] if first else None,
                     "run_boxes": res.boxes, "run_seconds": seconds,
                     "run_verified_beta": res.verified_beta, "stopped": res.stopped,
                     "boxes_per_second": res.boxes / max(seconds, 1e-9)})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv=None) -> int:
    """Command line of the benchmark (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--scheduler", default=None)
    ap.add_argument("--robust", action="store_true")
    ap.add_argument("--budget", type=int, default=4_000_000)
    ap.add_argument("--deltas", default="0.1,0.05,0.02,0.01,0.005")
    ap.add_argument("--tol", type=float, default=0.005)
    args = ap.parse_args(argv)
    model, network, weights = _pair(args.folder)
    metric = network.casadi_function(weights)
    deltas = [float(v) for v in args.deltas.split(",")]
    rows = []
    t0 = time.perf_counter()
    with dask_client(args.scheduler, args.workers) as client:
        workers = len(client.scheduler_info()["workers"])
        for robust in ([False, True] if args.robust else [False]):
            problem = rate_problem(model, metric, robust=robust, network=network, weights=weights)
            rows += _run(problem, model, metric, deltas, robust, client, args.budget, args.tol)
    lines = [f"# Verifier benchmark ({args.folder.name})", "",
             f"Command: `python {' '.join(sys.argv)}`; {workers} Dask workers on "
             f"{platform.platform()} ({os.cpu_count()} cores); "
             f"total {time.perf_counter() - t0:.0f} s."
             " One branch and bound per domain, stopped at the falsifier's worst rate minus "
             f"tol = {args.tol} or at {args.budget} boxes; a level β* − δ is listed with the "
             "boxes and seconds at which the proved bound first reached it (— : not within the "
             "budget).", "",
             "| domain | falsified worst β* | δ | level | boxes | seconds | run boxes/s |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['domain']} | {r['falsified_worst']:.4f} | {r['delta']} | "
                     f"{r['level']:.4f} | {r['boxes'] if r['proved'] else '—'} | "
                     f"{_fmt(r['seconds'])} | {r['boxes_per_second']:.0f} |")
    for dom in dict.fromkeys(r["domain"] for r in rows):
        r = next(v for v in rows if v["domain"] == dom)
        lines.append(f"\n{dom}: {r['run_boxes']} boxes in {r['run_seconds']:.0f} s, proved "
                     f"β ≥ {r['run_verified_beta']:.4f} (stopped: {r['stopped']}).")
    # beside, not inside, the run's report folder (that one holds only what the run writes)
    out = Path(__file__).resolve().parents[1] / "reports" / "benchmarks" / args.folder.name
    out.mkdir(parents=True, exist_ok=True)
    storage.write_text(out / "bench_verify.md", "\n".join(lines) + "\n")
    storage.write_json(out / "bench_verify.json", rows)
    return 0


def _fmt(v) -> str:
    return "—" if v is None else f"{v:.1f}"


if __name__ == "__main__":
    sys.exit(main())
