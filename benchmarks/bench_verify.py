"""Benchmark of the verifier: boxes per second, and cost as the target approaches the minimum.

Run from the repository root::

    python benchmarks/bench_verify.py reports/paper_example [--workers 2] [--scheduler ADDR]

It loads the pair saved in the report folder (``weights.npz``), finds the
worst rate with the falsifier, then proves targets ``β* − δ`` for decreasing
``δ`` on the nominal domain (and on the robust one with ``--robust``) and
writes ``bench_verify.md`` and ``bench_verify.json`` into
``reports/benchmarks/NAME/``: wall
time, boxes, boxes per second and the outcome per target, all measured in
this run.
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


def _run(problem, model, metric, targets, robust, client, budget):
    D = problem.domain_box
    starts = np.random.default_rng(0).uniform(D[:, 0], D[:, 1], (64, D.shape[0]))
    worst = Falsifier(model, metric, robust=robust).search(starts, problem).worst_rate
    rows = []
    for delta in targets:
        target = worst - delta
        t0 = time.perf_counter()
        res = verify(problem, target=target, max_boxes=budget, client=client)
        rows.append({"domain": "robust" if robust else "nominal", "falsified_worst": worst,
                     "delta": delta, "target": target, "proved": res.proved,
                     "stopped": res.stopped, "verified_beta": res.verified_beta,
                     "boxes": res.boxes, "seconds": time.perf_counter() - t0,
                     "boxes_per_second": res.boxes / max(res.seconds, 1e-9)})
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
    ap.add_argument("--deltas", default="0.1,0.05,0.02,0.01")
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
            rows += _run(problem, model, metric, deltas, robust, client, args.budget)
    lines = [f"# Verifier benchmark ({args.folder.name})", "",
             f"Command: `python {' '.join(sys.argv)}`; {workers} Dask workers on "
             f"{platform.platform()} ({os.cpu_count()} cores); "
             f"total {time.perf_counter() - t0:.0f} s."
             " The target is the falsifier's worst rate minus δ; each row is a fresh branch and "
             "bound that stops once the target is proved everywhere (or refuted, or the budget "
             "ends).", "",
             "| domain | δ | target | proved | stopped | verified β | boxes | seconds | boxes/s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['domain']} | {r['delta']} | {r['target']:.4f} | {r['proved']} | "
                     f"{r['stopped']} | {r['verified_beta']:.4f} | {r['boxes']} | "
                     f"{r['seconds']:.1f} | {r['boxes_per_second']:.0f} |")
    # beside, not inside, the run's report folder (that one holds only what the run writes)
    out = Path(__file__).resolve().parents[1] / "reports" / "benchmarks" / args.folder.name
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_verify.md").write_text("\n".join(lines) + "\n")
    (out / "bench_verify.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
