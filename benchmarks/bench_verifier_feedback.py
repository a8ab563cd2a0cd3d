"""Does the verifier's feedback earn a certificate that training alone does not?

Trains one pair of the paper's plant with the falsifier's and the verifier's
counterexamples (:class:`ccm_casadi.continuous_certificate.VerifierCounterexamples`,
``[training] verifier_boxes``), keeps the weights each time the verifier is
asked, and then bounds every one of those pairs with the same branch and bound
to the tolerance, with a larger budget (``--check-boxes``): so the table says
whether the pair training had before the verifier's points could have been
proved with more boxes alone, and what the final pair is proved to.

The default design is tighter than the paper example's (training margin
``β + 0.001`` instead of ``β + 0.005``, no robust rate), so that a pair that
passes every sampled check is not yet provable at ``β``.

Usage::

    python benchmarks/bench_verifier_feedback.py [--beta 0.26] [--margin 0.001]
        [--hidden 15,15,15] [--verifier-boxes 300000] [--check-boxes 1000000]
        [--workers 2] [--out reports/benchmarks/paper_example]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

from ccm_casadi import storage
from ccm_casadi.continuous_certificate import VerificationSettings, VerifierCounterexamples
from ccm_casadi.engine import dask_client
from ccm_casadi.errors import command_status
from ccm_casadi.falsify import FalsifierCounterexamples
from ccm_casadi.interval import lower_text
from ccm_casadi.model import load_model
from ccm_casadi.network import MetricNetwork
from ccm_casadi.report import versions, versions_text
from ccm_casadi.training import TrainingSettings, train
from ccm_casadi.verify import rate_problem, verify

ROOT = Path(__file__).resolve().parents[1]


class _Recording(VerifierCounterexamples):
    """The verifier of training, keeping the weights it was asked about."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.asked = []

    def __call__(self, weights, round_index):
        self.asked.append(np.array(weights, dtype=float))
        return super().__call__(weights, round_index)


def _bound(model, network, weights, tol, boxes, client) -> dict:
    """The pair's verified nominal rate to the tolerance (or the budget)."""
    problem = rate_problem(model, network.casadi_function(weights), network=network,
                           weights=weights)
    s = VerificationSettings()          # the run's batch and chunk
    res = verify(problem, tol=tol, max_boxes=boxes, batch=s.batch, chunk=s.chunk, client=client)
    return {"verified_beta": res.verified_beta, "falsified_worst": res.falsified_worst,
            "boxes": res.boxes, "stopped": res.stopped, "seconds": res.seconds}


def _parse(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--beta", type=float, default=0.26)
    p.add_argument("--margin", type=float, default=0.001)
    p.add_argument("--hidden", type=_widths, default=[15, 15, 15],
                   help="hidden layer widths, comma-separated (default 15,15,15)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--verifier-boxes", type=int, default=300_000)
    p.add_argument("--check-boxes", type=int, default=1_000_000)
    p.add_argument("--tol", type=float, default=5e-3)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=ROOT / "reports" / "benchmarks" / "paper_example")
    return p.parse_args(argv)


def _widths(text: str) -> list:
    """``--hidden``: comma-separated integers (MetricNetwork checks that they are positive)."""
    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"comma-separated integer widths, got {text!r}") from None


def main(argv=None) -> int:
    args = _parse(argv)
    storage.check_replaceable(args.out / "verifier_feedback.md",
                              title="# Training with the verifier's feedback")
    storage.check_replaceable(args.out / "verifier_feedback.json", keys=("settings", "asked"))
    model = load_model(ROOT / "problems" / "cstr.py")
    network = MetricNetwork.for_model(model, args.hidden)
    settings = TrainingSettings(beta=args.beta, beta_margin=args.margin, x_count=5, u_count=3,
                                r_count=3, rounds=12, seed=args.seed,
                                verifier_boxes=args.verifier_boxes)
    t0 = time.perf_counter()
    with dask_client(None, args.workers) as client:
        falsifier = FalsifierCounterexamples.for_training(model, network, settings, args.seed)
        verifier = _Recording(model, network, args.beta, max_boxes=args.verifier_boxes,
                              margin=args.margin, client=client, progress=print)
        result = train(model, network, settings, counterexamples=falsifier, verifier=verifier,
                       progress=lambda line: print(line) if line.startswith("round") else None)
        training_s = time.perf_counter() - t0
        bounds = [_bound(model, network, w, args.tol, args.check_boxes, client)
                  for w in verifier.asked]
    rows = [dict(asked, **{"bound_" + k: v for k, v in b.items()})
            for asked, b in zip(verifier.log, bounds, strict=True)]
    info = {"command": "python benchmarks/bench_verifier_feedback.py " + " ".join(
                argv if argv is not None else sys.argv[1:]),
            "versions": versions("dask"), "settings": vars(args) | {"out": str(args.out)},
            "weights": network.n_weights,
            "training_seconds": training_s, "rounds": len(result.rounds),
            "converged": result.converged, "asked": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    storage.write_json(args.out / "verifier_feedback.json", info)
    table = [f"| {r['round']} | {'yes' if r['proved'] else 'no'} | {r['boxes']} | "
             f"{lower_text(r['verified_beta'])} | {r['added']} | "
             f"{lower_text(r['bound_verified_beta'])} | "
             f"{r['bound_falsified_worst']:.4f} | {r['bound_boxes']} | {r['bound_stopped']} | "
             f"{r['bound_seconds']:.0f} |" for r in rows]
    template = (Path(__file__).parent / "bench_verifier_feedback.md.in").read_text(encoding="utf-8")
    text = template.format(
        beta=args.beta, margin=args.margin, hidden=network.hidden_layers,
        weights=network.n_weights, seed=args.seed, command=info["command"],
        verifier_boxes=args.verifier_boxes, check_boxes=args.check_boxes, tol=args.tol,
        workers=args.workers, training=f"{training_s:.0f}", rounds=len(result.rounds),
        converged="yes" if result.converged else "no", load=f"{os.getloadavg()[0]:.1f}",
        versions=versions_text(info["versions"]),
        table="\n".join(table))
    storage.write_text(args.out / "verifier_feedback.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(command_status(main))
