"""Benchmark of the verifier: boxes per second, and cost as the target approaches the minimum.

Run from the repository root::

    python benchmarks/bench_verify.py reports/paper_example [--workers 2] [--scheduler ADDR]
        [--out DIR]

It loads the pair saved in the report folder (``weights.npz``) and the
scenario of the same name, finds the worst rate ``β*`` with the falsifier
started as the run starts it (:func:`_run_starts`: the run's random starts
plus the held-out grid's lowest points), then runs one best-first branch and
bound per domain (nominal, and robust with ``--robust``), with the run's batch
and chunk sizes, until it proves ``β* − tol`` or spends its budget. Best
first splits only boxes whose bound is the lowest, so the moment the proved
bound first reaches ``β* − δ`` is what a search for that target alone costs:
the table gives, for decreasing ``δ``, the boxes and seconds at which each
level was first proved (read off the run's history), and the boxes per
second; absolute levels (``--levels``; by default the scenario's design β
for the nominal domain, its β_ℓ and the issue's 0.18 for the robust one) are
timed the same way. It writes ``bench_verify.md`` and ``bench_verify.json`` into
``--out`` (default ``reports/benchmarks/NAME/``), all measured in this run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ccm_casadi import storage
from ccm_casadi.certificate import certify, robust_rate
from ccm_casadi.continuous_certificate import VerificationSettings, falsifier_starts
from ccm_casadi.engine import dask_client
from ccm_casadi.errors import command_status
from ccm_casadi.falsify import Falsifier
from ccm_casadi.interval import lower_text, upper_text
from ccm_casadi.network import MetricNetwork
from ccm_casadi.report import versions, versions_text
from ccm_casadi.run import grid_starts, heldout_counts, training_settings
from ccm_casadi.scenario import load_scenario, resolve_scenario
from ccm_casadi.verify import rate_problem, verify


def _pair(folder: Path):
    """The scenario named like the report folder, its network and the saved weights."""
    scenario = load_scenario(resolve_scenario(folder.name))
    with np.load(folder / "weights.npz", allow_pickle=False) as z:
        weights = np.array(z["weights"])
        sizes = [int(v) for v in z["sizes"]]
        m_floor = float(z["m_floor"])
    network = MetricNetwork.for_model(scenario.model, hidden_layers=sizes[1:-1],
                                      m_floor=m_floor)
    return scenario, network, weights


def _run_starts(scenario, network, weights) -> dict:
    """The extra falsifier starts the run gives ``certify_continuous`` (per domain).

    As in ``ccm_casadi.run`` (``_certificate_stage`` and ``_verification_stage``):
    the 16 lowest points of the held-out grid, failing or not, for the nominal
    domain, and the robust grid's worst point for the robust one.
    """
    model = scenario.model
    counts, robust_counts = heldout_counts(model, training_settings(scenario).resolved(model),
                                           int(scenario.training.get("certify_factor", 3)))
    batch = network.batch(weights)
    cert = certify(batch, model, scenario.beta, counts["x"], counts["u"], counts["r"])
    rob = robust_rate(batch, model, robust_counts["x"], robust_counts["u"], robust_counts["r"])
    nominal, robust = grid_starts(cert, rob)
    return {False: nominal, True: robust}


def _falsify(problem, model, metric, settings, starts):
    """The worst rate found from the run's starts (``falsifier_starts``)."""
    return Falsifier(model, metric, robust=problem.robust).search(
        falsifier_starts(problem, settings, starts), problem)


def _run(problem, model, metric, deltas, levels, client, settings, starts):
    robust = problem.robust
    found = _falsify(problem, model, metric, settings, starts)
    worst = found.worst_rate
    budget = settings.robust_max_boxes if robust else settings.max_boxes
    t0 = time.perf_counter()
    res = verify(problem, tol=settings.tol, max_boxes=budget, batch=settings.batch,
                 chunk=settings.chunk, client=client,
                 upper=(worst, found.points[0]) if found.rates.size else None)
    seconds = time.perf_counter() - t0
    rows = []
    targets = [(res.falsified_worst - delta, delta, "") for delta in deltas] + [
        (level, res.falsified_worst - level, "given") for level in levels]
    for level, delta, kind in targets:
        first = next((h for h in res.history if h["verified_beta"] >= level), None)
        rows.append({"domain": "robust" if robust else "nominal",
                     "falsifier_worst": worst, "falsified_worst": res.falsified_worst,
                     "delta": delta, "level": level, "kind": kind,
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
    ap.add_argument("--levels", default=None,
                    help="absolute levels to time as well, 'nominal;robust' lists "
                         "(default: the scenario's design β and β_ℓ, and 0.18 robust)")
    ap.add_argument("--tol", type=float, default=0.005)
    ap.add_argument("--batch", type=int, default=None,
                    help="boxes split per round (default: the run's)")
    ap.add_argument("--out", type=Path, default=None,
                    help="folder for the table and json (default: "
                         "reports/benchmarks/FOLDER's name)")
    args = ap.parse_args(argv)
    try:
        deltas = [float(v) for v in args.deltas.split(",")]
        parts = None if args.levels is None else (args.levels.split(";") + [""])[:2]
        given = None if parts is None else {r: [float(v) for v in part.split(",") if v]
                                            for r, part in zip((False, True), parts, strict=True)}
    except ValueError:
        ap.error(f"--deltas and --levels must be comma-separated numbers (levels: "
                 f"'nominal;robust'), got {args.deltas!r} and {args.levels!r}")
    # beside, not inside, the run's report folder (that one holds only what the run writes)
    out = args.out or Path(__file__).resolve().parents[1] / "reports" / "benchmarks" / \
        args.folder.name
    storage.check_replaceable(out / "bench_verify.md", title="# Verifier benchmark")
    storage.check_replaceable(out / "bench_verify.json", keys=("domain", "level"))
    scenario, network, weights = _pair(args.folder)
    model = scenario.model
    metric = network.casadi_function(weights)
    levels = given if given is not None else {
        False: [scenario.beta], True: [scenario.beta_relaxed, 0.18]}
    # the run's verification settings (seed, falsifier starts, batch, chunk), this budget
    settings = VerificationSettings(**dict(dict(seed=scenario.seed, **scenario.verification),
                                           tol=args.tol, max_boxes=args.budget,
                                           robust_max_boxes=args.budget))
    if args.batch is not None:
        settings = replace(settings, batch=args.batch)
    starts = _run_starts(scenario, network, weights)
    rows = []
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    with dask_client(args.scheduler, args.workers) as client:
        workers = len(client.scheduler_info()["workers"])
        for robust in ([False, True] if args.robust else [False]):
            problem = rate_problem(model, metric, robust=robust, network=network, weights=weights)
            rows += _run(problem, model, metric, deltas, levels[robust], client, settings,
                         starts[robust])
    info = {"folder": args.folder.name, "command": " ".join(sys.argv), "workers": workers,
            "platform": platform.platform(), "cores": os.cpu_count(),
            "total": f"{time.perf_counter() - t0:.0f}", "load_start": f"{load:.1f}",
            "load_end": f"{os.getloadavg()[0]:.1f}", "batch": settings.batch,
            "chunk": settings.chunk, "as_run": "" if args.batch is not None else ", as the run",
            "tol": args.tol, "budget": args.budget,
            "versions": versions_text(versions("dask"))}
    out.mkdir(parents=True, exist_ok=True)
    storage.write_text(out / "bench_verify.md", markdown(rows, info))
    storage.write_json(out / "bench_verify.json", rows)
    return 0


def markdown(rows: list, info: dict) -> str:
    """The Markdown of :func:`main` from ``bench_verify.md.in``.

    ``rows`` are the rows of ``bench_verify.json``; ``info`` fills the header:
    ``folder``, ``command``, ``workers``, ``platform``, ``cores``, ``total``,
    ``load_start``, ``load_end``, ``batch``, ``chunk``, ``as_run``, ``tol``,
    ``budget`` and ``versions`` (a missing key raises ``KeyError``).
    """
    table = []
    for r in rows:
        delta = f"{r['delta']:.4f} (*given*)" if r["kind"] else f"{r['delta']}"
        # a given level as given; a level β* − δ the bound reaches rounded down, and the
        # worst rate found rounded up
        level = f"{r['level']:g}" if r["kind"] else lower_text(r["level"])
        table.append(f"| {r['domain']} | {upper_text(r['falsified_worst'])} | {delta} | "
                     f"{level} | {r['boxes'] if r['proved'] else '—'} | "
                     f"{_fmt(r['seconds'])} | {r['boxes_per_second']:.0f} |\n")
    summaries = []
    for dom in dict.fromkeys(r["domain"] for r in rows):
        r = next(v for v in rows if v["domain"] == dom)
        summaries.append(f"\n{dom}: {r['run_boxes']} boxes in {r['run_seconds']:.0f} s, proved "
                         f"β ≥ {lower_text(r['run_verified_beta'])} (stopped: {r['stopped']}); "
                         f"the falsifier's worst rate {upper_text(r['falsifier_worst'])}.\n")
    template = (Path(__file__).parent / "bench_verify.md.in").read_text(encoding="utf-8")
    return template.format(table="".join(table), summaries="".join(summaries), **info)


def _fmt(v) -> str:
    return "—" if v is None else f"{v:.1f}"


if __name__ == "__main__":
    sys.exit(command_status(main))
