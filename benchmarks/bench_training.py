"""Training benchmark: the package's IPOPT training against a PyTorch peer.

In one process and on the same data (the scenario's grid, face points,
cross-parameter points and check sets), with the same network, parametrisation,
loss, initial weights and counterexample-guided refinement, this runs

* ``ipopt``: :func:`ccm_casadi.training.train` (IPOPT, Gauss–Newton Hessian, the default);
* ``ipopt-lm``: the same with IPOPT's limited-memory (L-BFGS) Hessian;
* ``torch-lbfgs``: PyTorch full-batch L-BFGS (strong Wolfe line search);
* ``torch-adam``: PyTorch full-batch Adam,

and judges each pair with :func:`ccm_casadi.certificate.certify` on the
held-out grid, :func:`ccm_casadi.certificate.robust_rate`, the falsifier and,
with box budgets, :func:`ccm_casadi.verify.verify` on the nominal domain (β)
and on the robust domain (β_ℓ, Proposition 1), and how loose the verifier's
bound is on it (:func:`bound_gaps`). It writes a markdown table and
a json into ``reports/benchmarks/NAME/``.

Usage::

    python benchmarks/bench_training.py [scenario] [--out reports/benchmarks/paper_example]
        [--repeat 3] [--verify-boxes 600000] [--verify-robust-boxes 6500000]
        [--gap-boxes 2000]

With ``--repeat N`` every method is trained ``N`` times, interleaved, and the
table gives each method's median run, every run's wall time and, run by run,
IPOPT's time over the fastest peer's (the host's speed drifts: single runs
of the same code gave 0.87× and 1.01× on one day).

PyTorch is an optional dependency (``pip install -e .[bench]``).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ccm_casadi import storage
from ccm_casadi.certificate import certify, heldout_axis, robust_rate
from ccm_casadi.engine import dask_client
from ccm_casadi.errors import command_status
from ccm_casadi.interval import lower_text
from ccm_casadi.network import MetricNetwork
from ccm_casadi.report import versions, versions_text
from ccm_casadi.run import resolve_scenario, training_settings
from ccm_casadi.scenario import load_scenario
from ccm_casadi.seeds import falsified_rates
from ccm_casadi.training import (
    _BatchLoss,
    _check_distinct,
    _check_sets,
    _distinct_rows,
    _rates,
    _refine,
    _stalled,
    face_data,
    grid_data,
    train,
)

ROOT = Path(__file__).resolve().parents[1]
#: The package's training, by the Hessian IPOPT uses (``TrainingSettings.hessian``).
IPOPT_METHODS = {"ipopt": "gauss-newton", "ipopt-lm": "limited-memory"}


def torch_loss_factory(network: MetricNetwork, epsilon: float, diagonal_floor: float = 0.0,
                       diagonal_weight: float = 1.0, weight_decay: float = 0.0):
    """The package's loss (hinge at ``2ε`` on ``λ_min(Ω)``, n ≤ 2) in PyTorch.

    Parameters
    ----------
    network : MetricNetwork
        Architecture (the flat weight layout of :class:`MetricNetwork`).
    epsilon : float
        Margin ``ε``.
    diagonal_floor, diagonal_weight : float
        The hinge ``w·max(0, c − L_kk)`` on ``L``'s diagonal at every state and
        successor (``TrainingSettings.diagonal_floor``, ``diagonal_weight``).
    weight_decay : float
        ``λ`` of the ridge term ``½ λ ‖θ‖²`` (``TrainingSettings.weight_decay``).

    Returns
    -------
    callable
        ``make(data) -> (loss(theta), satisfied(theta))`` on a torch weight vector.
    """
    import torch

    n, m = network.n, network.m
    sizes = network.sizes
    lo = np.concatenate([network.x_box[:, 0], network.r_box[:, 0]])
    hi = np.concatenate([network.x_box[:, 1], network.r_box[:, 1]])
    rows, cols = np.tril_indices(n)

    def make(data):
        N = len(data)
        Z = np.vstack([np.hstack([data.x, data.r_metric]), np.hstack([data.x_next, data.r_metric])])
        # as the package does: one evaluation per distinct (x, r̂), a hinge weighted by √(uses)
        Z, inverse, uses = _distinct_rows((Z - lo) * (2.0 / (hi - lo)) - 1.0)
        Z = torch.tensor(Z, dtype=torch.float64)
        at_x, at_next = torch.tensor(inverse[:N]), torch.tensor(inverse[N:])
        floor_scale = torch.tensor(diagonal_weight * np.sqrt(uses))[:, None]
        A = torch.tensor(data.A)
        B = torch.tensor(data.B)
        omb = torch.tensor(1.0 - data.beta)[:, None, None]

        diag = network._diag_index()

        def outputs(theta):
            h, k = Z, 0
            for i, (a, o) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
                W = theta[k:k + a * o].reshape(a, o).T  # column-major (o, a)
                k += a * o
                h = h @ W.T + theta[k:k + o]
                k += o
                if i < len(sizes) - 2:
                    h = torch.tanh(h)
            return h

        def lam_min(theta, h=None):
            h = outputs(theta) if h is None else h
            L = torch.zeros(h.shape[0], n, n, dtype=torch.float64)
            L[:, rows, cols] = h[:, :rows.size]
            M = L @ L.transpose(1, 2) + network.m_floor * torch.eye(n, dtype=torch.float64)
            K = h[at_x, rows.size:rows.size + m * n].reshape(N, m, n)
            Phi = A + B @ K
            Om = omb * M[at_x] - Phi.transpose(1, 2) @ M[at_next] @ Phi
            if n == 2:
                a, b, c = Om[:, 0, 0], Om[:, 0, 1], Om[:, 1, 1]
                return 0.5 * (a + c) - torch.sqrt(0.25 * (a - c) ** 2 + b ** 2 + 1e-12)
            return torch.linalg.eigvalsh(0.5 * (Om + Om.transpose(1, 2)))[:, 0]

        def loss(theta):
            h = outputs(theta)
            r = torch.clamp(2 * epsilon - lam_min(theta, h), min=0.0)
            q = floor_scale * torch.clamp(diagonal_floor - h[:, diag], min=0.0)
            return (0.5 * (r * r).sum() + (0.5 * (q * q).sum() if diagonal_floor > 0 else 0.0)
                    + (0.5 * weight_decay * (theta * theta).sum() if weight_decay else 0.0))

        def satisfied(theta):
            with torch.no_grad():
                return bool((lam_min(theta) >= epsilon).all())

        return loss, satisfied

    return make


#: A peer's solve of a round ends, as the package's does (``training._stalled`` over
#: ``training._STALL_WINDOW``), when
#: the hinges' part of the loss fell by less than 10 % over this many of its checks: two
#: L-BFGS steps of 20 iterations (40 ≥ the package's 25 IPOPT iterations), and for Adam,
#: checked every 50 steps, 250 steps.
PEER_STALL = {"lbfgs": 2, "adam": 5}


def _hinge_part(loss, theta, decay: float) -> float:
    """The loss without its ridge term ``½ λ ‖θ‖²`` (what the stall test watches)."""
    import torch

    with torch.no_grad():
        f = float(loss(theta))
        return f - 0.5 * decay * float(theta @ theta) if decay else f


def torch_train(model, network, settings, method: str, progress=print, max_steps=None,
                time_budget=None, threads: int = 1):
    """Counterexample-guided training with a PyTorch optimiser on the package's data.

    As in the package's training, a round's solve ends once every training
    point has ``λ_min(Ω) ≥ ε`` or when the hinges' part of the loss stalls
    (:data:`PEER_STALL`), and the training has converged when no check point
    and no training point has a rate below ``β + beta_margin/2``.

    Parameters
    ----------
    model : Model
        The plant.
    network : MetricNetwork
        Architecture.
    settings : TrainingSettings
        The package's settings (rates, grid, budgets, seed).
    method : str
        ``"lbfgs"`` or ``"adam"``.
    progress : callable
        Receives a line per round.
    time_budget : float, optional
        Seconds after which the peer stops (checked between steps; the pair so
        far is judged as not converged).
    max_steps : int, optional
        Optimiser steps per round (default: 20 × ``max_iter`` L-BFGS
        iterations, 20 000 Adam steps); the benchmark uses 2 000 and 3 000.
    threads : int
        PyTorch's intra-op threads (default 1, like the package's training,
        which runs on one BLAS thread).

    Returns
    -------
    dict
        ``weights``, ``seconds``, ``rounds``, ``converged``, ``points``.
    """
    import torch

    torch.set_num_threads(threads)
    s = settings.resolved(model)
    t0 = time.perf_counter()
    data, _ = grid_data(model, s)
    if s.face_points:
        data = data.concat(face_data(model, data.x, data.r_plant, data.r_metric, data.beta))
    check_sets = _check_sets(model, s)
    distinct = _check_distinct(check_sets)
    theta = torch.tensor(network.initial_weights(s.seed), dtype=torch.float64,
                         requires_grad=True)
    decay = s.weight_decay or 0.0
    make = torch_loss_factory(network, s.epsilon, s.diagonal_floor, s.diagonal_weight, decay)
    converged, k = False, 0

    def out_of_time():
        return time_budget is not None and time.perf_counter() - t0 > time_budget

    for k in range(1, s.rounds + 1):
        loss, satisfied = make(data)
        steps = 0
        if method == "lbfgs":
            opt = torch.optim.LBFGS([theta], lr=1.0, max_iter=20, history_size=20,
                                    tolerance_grad=1e-14, tolerance_change=1e-16,
                                    line_search_fn="strong_wolfe")
            budget = max_steps or 20 * s.max_iter

            def closure(opt=opt, loss=loss):
                opt.zero_grad()
                f = loss(theta)
                f.backward()
                return f

            hinges = []
            while steps < budget and not satisfied(theta) and not out_of_time():
                opt.step(closure)
                steps += 20
                hinges.append(_hinge_part(loss, theta, decay))
                if _stalled(hinges, PEER_STALL["lbfgs"]):
                    break
        else:
            opt = torch.optim.Adam([theta], lr=1e-3)
            budget = max_steps or 20_000
            hinges = []
            while steps < budget:
                if steps % 50 == 0:
                    if satisfied(theta) or out_of_time():
                        break
                    hinges.append(_hinge_part(loss, theta, decay))
                    if _stalled(hinges, PEER_STALL["adam"]):
                        break
                opt.zero_grad()
                f = loss(theta)
                f.backward()
                opt.step()
                steps += 1
        w = theta.detach().numpy().copy()
        last_data, last_w = data, w
        # the package's check, float32 screen included (the same refinement for every method)
        data, added, violations, checked, worst, _ = _refine(
            network.batch(w), check_sets, data, s, distinct, network.batch(w, np.float32))
        progress(f"  {method} round {k}: {steps} steps, satisfied={satisfied(theta)}, "
                 f"check {violations}/{checked} (worst {worst:+.4f}), "
                 f"{time.perf_counter() - t0:.1f} s")
        # the package's test: no check violation and no training point below β + margin/2
        slack = _rates(network.batch(w), last_data) - last_data.beta
        if violations == 0 and not np.any(slack <= -0.5 * s.beta_margin):
            converged = True
            break
        if out_of_time():
            progress(f"  {method}: time budget of {time_budget:.0f} s spent")
            break
    w = theta.detach().numpy().copy()
    return {"weights": w, "seconds": time.perf_counter() - t0, "rounds": k,
            "converged": converged, "points": len(data),
            "fraction_satisfied": float(_BatchLoss(network, last_data, s.epsilon)
                                        .satisfied(last_w).mean())}


def judge(model, network, weights, scenario, settings, verify_boxes: int = 0,
          client=None, robust_boxes: int = 0, gap_boxes: int = 0) -> dict:
    """Held-out grid, robust rate, falsifier and (with budgets) verifier and bound gaps of a pair.

    Parameters
    ----------
    model : Model
        The plant.
    network : MetricNetwork
        Architecture.
    weights : ndarray
        Flat weights.
    scenario : Scenario
        Gives ``β`` and the certificate factor.
    settings : TrainingSettings
        Resolved settings (grid counts).
    verify_boxes : int
        Box budget of the verifier (:func:`ccm_casadi.verify.verify`, nominal
        domain, target ``β``: it stops once the design rate is proved or
        refuted); 0: not run.
    client : dask.distributed.Client, optional
        Where the verifier's boxes run (this process when None).
    robust_boxes : int
        Box budget of the verifier on the robust domain (Proposition 1, target
        ``β_ℓ``: it stops once that rate is proved or refuted); 0: not run. It
        is not run either when the falsifier found a point below ``β_ℓ``: that
        point refutes the rate.
    gap_boxes : int
        Random boxes per domain for :func:`bound_gaps`; 0: not run.

    Returns
    -------
    dict
        ``heldout_fraction``, ``heldout_worst``, ``robust_beta`` (sampled grids),
        ``falsified_nominal``, ``falsified_robust`` (worst points found on the
        continuous domain), ``verified_beta``, ``verified_seconds``,
        ``design_proved``, and on the robust domain ``robust_verified_beta``,
        ``robust_verified_seconds`` and ``robust_design_proved`` (None when not
        run; ``robust_design_proved`` is False when the falsifier refuted it),
        ``gap_nominal`` and ``gap_robust`` (:func:`bound_gaps`, None when not
        run).
    """
    batch = network.batch(weights)
    factor = int(scenario.training.get("certify_factor", 3))
    xc, uc = heldout_axis(settings.x_count, factor), heldout_axis(settings.u_count, factor)
    cert = certify(batch, model, scenario.beta, xc, uc, heldout_axis(settings.r_count, factor))
    rob = robust_rate(batch, model, xc, uc, max(3, settings.robust_r_count + 2))
    found = falsified_rates(model, network, weights, seed=scenario.seed)
    out = {"heldout_fraction": cert.fraction, "heldout_worst": cert.worst_rate,
           "robust_beta": rob.beta_robust, "falsified_nominal": found["nominal"],
           "falsified_robust": found["robust"], "verified_beta": None,
           "verified_seconds": None, "design_proved": None, "robust_verified_beta": None,
           "robust_verified_seconds": None, "robust_design_proved": None,
           "gap_nominal": None, "gap_robust": None}
    if gap_boxes:
        gaps = bound_gaps(model, network, weights, gap_boxes, seed=scenario.seed)
        out.update(gap_nominal=gaps["nominal"], gap_robust=gaps["robust"])
    if verify_boxes:
        res = _verified(model, network, weights, False, scenario.beta, verify_boxes, client)
        out.update(verified_beta=res.verified_beta, verified_boxes=res.boxes,
                   verified_seconds=res.seconds, verified_stopped=res.stopped,
                   design_proved=bool(res.proved))
    if robust_boxes and found["robust"] < scenario.beta_relaxed:
        out["robust_design_proved"] = False   # refuted at the falsifier's point
    elif robust_boxes:
        res = _verified(model, network, weights, True, scenario.beta_relaxed, robust_boxes,
                        client)
        out.update(robust_verified_beta=res.verified_beta, robust_verified_boxes=res.boxes,
                   robust_verified_seconds=res.seconds, robust_verified_stopped=res.stopped,
                   robust_design_proved=bool(res.proved))
    return out


def bound_gaps(model, network, weights, boxes: int, width: float = 0.125, samples: int = 64,
               seed: int = 0) -> dict:
    """How loose the verifier's bound is on a pair: the median gap on random boxes.

    On each domain (nominal, robust) the same ``boxes`` random boxes of
    ``width`` times the domain in every coordinate are bounded with
    :func:`ccm_casadi.verify.box_bounds`, and each box is sampled at
    ``samples`` random points. A box's gap is the lowest sampled rate minus
    its bound (``inf`` where nothing is proved). The verifier's boxes to a
    given level grow with this gap, which is second order in a box's width.

    Parameters
    ----------
    model : Model
        The plant whose rate is bounded.
    network : MetricNetwork
        The pair's architecture.
    weights : ndarray
        The pair's flat weights.
    boxes : int
        Random boxes per domain.
    width : float
        Side of a box relative to the domain's.
    samples : int
        Random points per box.
    seed : int
        Seed of the boxes and points (the robust domain uses ``seed + 1``).

    Returns
    -------
    dict
        ``{"nominal": float or None, "robust": float or None}``: the median
        gap over the boxes with a domain point and a finite sampled rate
        (None when there are none).
    """
    from ccm_casadi.verify import box_bounds, centre_rates, rate_problem

    metric = network.casadi_function(weights)
    out = {}
    for robust in (False, True):
        problem = rate_problem(model, metric, robust=robust, network=network, weights=weights)
        D = problem.domain_box
        span = D[:, 1] - D[:, 0]
        rng = np.random.default_rng(seed + int(robust))
        lo = D[:, 0] + rng.uniform(0.0, 1.0, (boxes, D.shape[0])) * span * (1.0 - width)
        res = box_bounds(problem, lo, lo + width * span)
        # the points inside the boxes as shrunk to their domain points
        t = rng.uniform(0.0, 1.0, (boxes, samples, D.shape[0]))
        Z = res["lo"][:, None, :] + t * (res["hi"] - res["lo"])[:, None, :]
        rates = centre_rates(problem, Z.reshape(-1, D.shape[0])).reshape(boxes, samples)
        keep = (res["lower"] < np.inf) & np.any(np.isfinite(rates), axis=1)
        with np.errstate(invalid="ignore"):
            gap = np.nanmin(np.where(np.isfinite(rates), rates, np.nan)[keep], axis=1)
        gap = gap - res["lower"][keep]
        out["robust" if robust else "nominal"] = float(np.median(gap)) if gap.size else None
    return out


def _verified(model, network, weights, robust: bool, target: float, boxes: int, client):
    """The verifier on one domain of a pair, stopped once ``target`` is proved or refuted."""
    from ccm_casadi.verify import rate_problem, verify

    problem = rate_problem(model, network.casadi_function(weights), robust=robust,
                           network=network, weights=weights)
    return verify(problem, target=target, tol=0.005, max_boxes=int(boxes), client=client)


def main(argv=None) -> int:
    """Run the benchmark and write ``bench_training.md`` and ``bench_training.json``.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit status.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default="paper_example")
    parser.add_argument("--out", default=None, help="folder for the table and json")
    parser.add_argument("--methods", default="ipopt,ipopt-lm,torch-lbfgs,torch-adam")
    parser.add_argument("--time-budget", type=float, default=300.0,
                        help="seconds after which a PyTorch peer stops (default 300)")
    parser.add_argument("--peer-threads", type=int, default=1,
                        help="PyTorch threads of the peers (default 1: the package's training "
                             "runs on one BLAS thread)")
    parser.add_argument("--seed", type=int, default=None,
                        help="training seed (default: the scenario's seed, or its first seed)")
    parser.add_argument("--verify-boxes", type=int, default=0,
                        help="box budget of the verifier per pair, which stops once the design "
                             "rate is proved (default 0: not run)")
    parser.add_argument("--workers", type=int, default=2,
                        help="Dask workers of the verifier (default 2; 0: this process)")
    parser.add_argument("--verify-robust-boxes", type=int, default=0,
                        help="box budget of the verifier on the robust domain per pair, which "
                        "stops once the design rate β_ℓ is proved or refuted (default 0: not "
                        "run)")
    parser.add_argument("--gap-boxes", type=int, default=0,
                        help="random boxes per domain on which each pair's bound gap is "
                        "measured (bound_gaps; default 0: not run)")
    parser.add_argument("--keep-weights", action="store_true",
                        help="also save each method's weights next to the table")
    parser.add_argument("--repeat", type=int, default=1,
                        help="train every method this many times, interleaved (all methods "
                             "once, then again), and report the median wall time (default 1)")
    args = parser.parse_args(argv)
    if args.repeat < 1:
        parser.error(f"--repeat must be at least 1, got {args.repeat}")
    unknown = set(args.methods.split(",")) - {*IPOPT_METHODS, "torch-lbfgs", "torch-adam"}
    if unknown:
        parser.error(f"--methods: unknown {', '.join(sorted(unknown))} (known: "
                     f"{', '.join([*IPOPT_METHODS, 'torch-lbfgs', 'torch-adam'])})")
    if not args.time_budget > 0:   # NaN too
        parser.error(f"--time-budget must be a positive number of seconds, got "
                     f"{args.time_budget}")
    for name in ("verify_boxes", "verify_robust_boxes", "gap_boxes", "workers"):
        if getattr(args, name) < 0:
            parser.error(f"--{name.replace('_', '-')} must be at least 0, got "
                         f"{getattr(args, name)}")
    path = resolve_scenario(args.scenario)
    scenario = load_scenario(path)
    seed = args.seed if args.seed is not None else (
        scenario.seeds[0] if scenario.seeds else scenario.seed)
    scenario = replace(scenario, seed=seed)
    model = scenario.model
    # not the run's report folder: that one holds only what the run command writes
    out = Path(args.out) if args.out else ROOT / "reports" / "benchmarks" / path.stem
    storage.check_replaceable(out / "bench_training.md", title="# Training benchmark")
    storage.check_replaceable(out / "bench_training.json", keys=("scenario", "settings"))
    out.mkdir(parents=True, exist_ok=True)
    network = MetricNetwork.for_model(model, scenario.hidden_layers)
    settings = training_settings(scenario)
    resolved = settings.resolved(model)
    with contextlib.ExitStack() as stack:
        client = (stack.enter_context(dask_client(None, args.workers))
                  if (args.verify_boxes or args.verify_robust_boxes) and args.workers > 0
                  else None)
        methods = args.methods.split(",")
        # interleaved: a change in the host's speed during the run falls on every method
        runs = {method: [] for method in methods}
        for k in range(args.repeat):
            for method in methods:
                print(f"== {method}" + (f" (repeat {k + 1} of {args.repeat})"
                                        if args.repeat > 1 else ""), flush=True)
                runs[method].append(_train_method(method, model, network, settings, args))
        rows = [_judge_method(method, runs[method], model, network, resolved, scenario, args,
                              out, client) for method in methods]
    return _write(rows, out, path, scenario, network, seed, args, argv)


def _train_method(method, model, network, settings, args) -> dict:
    """Train one method's pair once: its weights, wall time and round figures."""
    if method in IPOPT_METHODS:
        t0 = time.perf_counter()
        res = train(model, network, replace(settings, hessian=IPOPT_METHODS[method]),
                    progress=lambda line: print("  " + line))
        run = {"weights": res.weights, "seconds": time.perf_counter() - t0,
               "rounds": len(res.rounds), "converged": res.converged,
               "points": res.points, "fraction_satisfied": res.rounds[-1].fraction_satisfied,
               "split": _time_split(res)}
    else:
        kind = method.split("-", 1)[1]
        run = torch_train(model, network, settings, kind,
                          max_steps=2000 if kind == "lbfgs" else 3000,
                          time_budget=args.time_budget, threads=args.peer_threads)
    return run


def _judge_method(method, runs, model, network, resolved, scenario, args, out,
                  client) -> dict:
    """One row of the table: the median of a method's runs, its pair judged once.

    The row's wall time and time split are those of the run with the median
    wall time (the lower median for an even count); ``all_seconds`` lists every
    run's, and ``same_pair`` says whether every run gave the same weights.
    """
    order = sorted(range(len(runs)), key=lambda i: runs[i]["seconds"])
    run = runs[order[(len(runs) - 1) // 2]]
    same = all(np.array_equal(r["weights"], runs[0]["weights"]) for r in runs)
    if not same:
        print(f"  {method}: the runs gave different weights; the median run's pair is judged")
    verdict = judge(model, network, run["weights"], scenario, resolved, args.verify_boxes,
                    client, args.verify_robust_boxes, args.gap_boxes)
    row = {"method": method, "seconds": run["seconds"],
           "all_seconds": [r["seconds"] for r in runs], "same_pair": same,
           "rounds": run["rounds"], "converged": run["converged"], "points": run["points"],
           "fraction_satisfied": run["fraction_satisfied"], "split": run.get("split"),
           **verdict}
    # training and then verifying the design rate, the time a user waits for a proved pair
    row["to_verified_design"] = (run["seconds"] + verdict["verified_seconds"]
                                 if verdict["design_proved"] else None)
    # and then the robust design rate too (Proposition 1): a pair that meets the whole design
    row["to_verified_both"] = (row["to_verified_design"] + verdict["robust_verified_seconds"]
                               if verdict["design_proved"] and verdict["robust_design_proved"]
                               else None)
    if args.keep_weights:
        np.save(out / f".bench_weights_{method}.npy", run["weights"])
    print("  ", {k: v for k, v in row.items()}, flush=True)
    return row


def _time_split(res) -> dict:
    """Where an IPOPT training's wall time went, from its round logs (seconds).

    ``checks``: each round's time outside its solve (the check of the held-out
    sets, the counterexamples, the verifier when asked); ``passes``: the
    oracle's forward and backward passes; ``product``: forming ``JᵀJ``;
    ``ipopt``: the rest of the solves (IPOPT's linear solves and line search);
    ``setup``: the rest (grid, face points, check sets).
    """
    rounds = res.rounds
    split = {"iterations": sum(r.iterations for r in rounds),
             "checks": sum(r.seconds - r.solve_seconds for r in rounds),
             "passes": sum(r.evaluation_seconds for r in rounds),
             "product": sum(r.product_seconds for r in rounds),
             "ipopt": sum(r.solve_seconds - r.evaluation_seconds - r.product_seconds
                          for r in rounds)}
    split["setup"] = res.seconds - sum(r.seconds for r in rounds)
    return split


def _split_text(rows) -> str:
    """The time split of each IPOPT method against half the fastest peer's time."""
    peers = [r["seconds"] for r in rows if r["method"].startswith("torch-")]
    lines = []
    for r in rows:
        sp = r.get("split")
        if not sp:
            continue
        outside = sp["setup"] + sp["checks"] + sp["ipopt"]
        line = (f"| {r['method']} | {r['seconds']:.1f} | {sp['iterations']} | "
                f"{sp['setup']:.1f} | {sp['checks']:.1f} | {sp['passes']:.1f} | "
                f"{sp['product']:.1f} | {sp['ipopt']:.1f} | {outside:.1f} | "
                + (f"{0.5 * min(peers):.1f} |" if peers else "— |"))
        lines.append(line)
    return "\n".join(lines) if lines else "| — | | | | | | | | | |"


def _repeat_text(rows, repeat: int) -> str:
    """How often each method was trained, every run's wall time and the paired ratios."""
    if repeat == 1:
        return "Each method was trained once."
    times = "; ".join(f"{r['method']} " + " / ".join(f"{t:.1f}" for t in r["all_seconds"])
                      for r in rows)
    text = (f"Each method was trained {repeat} times, interleaved (every method once, then "
            f"again), and each row is its run with the median wall time (all runs, in "
            f"seconds: {times}).")
    peers = [r["all_seconds"] for r in rows if r["method"].startswith("torch-")]
    for r in rows:
        if r["method"] in IPOPT_METHODS and peers:
            ratios = [t / min(p[k] for p in peers) for k, t in enumerate(r["all_seconds"])]
            text += (f" {r['method']} over the fastest peer of the same repeat: "
                     + ", ".join(f"{v:.2f}" for v in ratios) + ".")
    differ = [r["method"] for r in rows if not r["same_pair"]]
    if differ:
        text += f" **The runs of {', '.join(differ)} gave different weights.**"
    else:
        text += " Every method gave the same weights in every run."
    return text


def _write(rows, out, path, scenario, network, seed, args, argv) -> int:
    """Write ``bench_training.json`` and ``bench_training.md`` (:func:`markdown` of it)."""
    info = {"scenario": str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path),
            "name": path.stem, "beta": scenario.beta, "beta_relaxed": scenario.beta_relaxed,
            "weights": network.n_weights, "versions": versions("torch"),
            "settings": {"verify_boxes": args.verify_boxes,
                         "verify_robust_boxes": args.verify_robust_boxes,
                         "gap_boxes": args.gap_boxes, "workers": args.workers,
                         "time_budget": args.time_budget, "peer_threads": args.peer_threads,
                         "repeat": args.repeat},
            "weight_decay": scenario.training.get("weight_decay") or 0.0,
            "load_end": os.getloadavg()[0], "rows": rows}
    info["seed"], info["command"] = seed, "python benchmarks/bench_training.py " + " ".join(
        argv if argv is not None else sys.argv[1:])
    storage.write_json(out / "bench_training.json", info)
    text = markdown(info)
    storage.write_text(out / "bench_training.md", text)
    print(text)
    return 0


def _decay_text(decay: float) -> str:
    """The loss's ridge term, as the table's notes give it."""
    if not decay:
        return "no ridge term on the weights"
    return (f"the ridge term ½λ‖θ‖² on the weights with the scenario's weight decay "
            f"λ = {decay:g}")


def markdown(info: dict) -> str:
    """``bench_training.md`` from the contents of ``bench_training.json``.

    Parameters
    ----------
    info : dict
        What :func:`main` writes: ``name``, ``beta``, ``beta_relaxed``,
        ``weights``, ``seed``, ``command``, ``versions``, ``settings``
        (``verify_boxes``, ``verify_robust_boxes``, ``gap_boxes``, ``workers``,
        ``time_budget``, ``peer_threads``, ``repeat``), ``load_end`` and
        ``rows``.

    Returns
    -------
    str
        The Markdown (from ``bench_training.md.in``).
    """
    rows, st = info["rows"], info["settings"]

    def fmt(v, spec):
        return "—" if v is None else format(v, spec)

    template = (Path(__file__).parent / "bench_training.md.in").read_text(encoding="utf-8")
    peers = [r["seconds"] for r in rows if r["method"].startswith("torch-")]
    table = []
    for r in rows:
        ratio = r["seconds"] / min(peers) if peers else None
        vb = "—" if r["verified_beta"] is None else lower_text(r["verified_beta"])
        if r.get("robust_verified_beta") is not None:
            vr = lower_text(r["robust_verified_beta"])
        else:
            vr = "refuted" if r.get("robust_design_proved") is False else "—"
        table.append(f"| {r['method']} | {r['seconds']:.1f} | {fmt(ratio, '.2f')} | "
                     f"{r['rounds']} | {r['converged']} | "
                     f"{r['fraction_satisfied']:.4f} | {r['heldout_fraction']:.5f} | "
                     f"{r['heldout_worst']:.4f} | {r['robust_beta']:.4f} | "
                     f"{r['falsified_nominal']:.4f} | {r['falsified_robust']:.4f} | "
                     f"{fmt(r.get('gap_nominal'), '.3f')} | {fmt(r.get('gap_robust'), '.3f')} | "
                     f"{vb} | {fmt(r['verified_seconds'], '.1f')} | "
                     f"{fmt(r['to_verified_design'], '.1f')} | {vr} | "
                     f"{fmt(r.get('robust_verified_seconds'), '.1f')} | "
                     f"{fmt(r.get('to_verified_both'), '.1f')} |")
    return template.format(
        name=info["name"], beta=info["beta"], beta_relaxed=info["beta_relaxed"],
        weights=info["weights"], boxes=st["verify_boxes"],
        robust_boxes=st.get("verify_robust_boxes", 0), gap_boxes=st.get("gap_boxes", 0),
        workers=st["workers"],
        seed=info["seed"], command=info["command"], versions=versions_text(info["versions"]),
        budget=f"{st['time_budget']:.0f}", threads=st["peer_threads"],
        load=f"{info['load_end']:.1f}", table="\n".join(table), split=_split_text(rows),
        decay=_decay_text(info.get("weight_decay", 0.0)),
        repeats=_repeat_text(rows, st["repeat"]))


if __name__ == "__main__":
    raise SystemExit(command_status(main))
