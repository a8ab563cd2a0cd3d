"""Seed study: the paper example's pair trained from several seeds, as Dask tasks.

Run from the repository root (in the project's virtual environment)::

    python benchmarks/bench_seeds.py [--seeds 0,1,2] [--workers 2] [--scheduler ADDR]
                                     [--verify-boxes N] [--starts 48] [--samples 200000]
                                     [--timeout 3600]
                                     [--scenario paper_example] [--out DIR]

For every seed, one Dask task trains the pair exactly as
``python -m ccm_casadi.run NAME --retrain`` trains each candidate seed:
:func:`ccm_casadi.seeds.train_candidate` (the scenario's
:func:`ccm_casadi.run.training_settings` with the seed replaced, the falsifier's
counterexamples of :class:`ccm_casadi.falsify.FalsifierCounterexamples` seeded
with the same seed and the face points of :func:`ccm_casadi.training.train`; the
same call ``run._train_pair`` makes for a single ``design.seed``), then judges it:

* the held-out grid certificate at ``β`` (:func:`ccm_casadi.certificate.certify`,
  the grid :func:`ccm_casadi.run.heldout_counts` gives, as ``run.py`` does) and
  the sampled robust rate on the robust grid (:func:`ccm_casadi.certificate.robust_rate`);
* the worst nominal and robust rates found over the continuous domain, an upper
  bound of the true minimum: :class:`ccm_casadi.falsify.Falsifier` started as in
  :mod:`ccm_casadi.continuous_certificate` (``--starts`` seeded random points and
  the box vertices) and from the held-out grid's 16 lowest points (robust: the
  robust grid's worst and the nominal worst) and the 16 lowest points of a seeded
  sample of ``--samples`` uniform points and as many with ``x+`` on a face of ``X``;
* where that worst point lies (faces of ``x``, ``x+``, ``u``, ``r``), the
  eigenvalues of ``M(x)`` and ``M(x+)`` there, how much of the critical quadratic
  form the floor ``m_floor I`` supplies, and the rate at that point with the same
  ``L`` and ``K`` but half the floor (does the floor limit the rate?).

With ``--verify-boxes N`` the client process then runs the branch and bound of
:func:`ccm_casadi.verify.verify` on the nominal domain with a budget of ``N``
boxes for every pair, on the same cluster (the scenario's ``[verification]``
tolerance; the falsifier is restarted from the verifier's worst box).

A default run starts a local cluster of ``--workers`` processes (one thread
each); ``--scheduler ADDR`` uses an existing one. Every figure is measured in
the run; nothing is copied from earlier results. The table and the full
results go to ``DIR/seed_study.md`` and ``DIR/seed_study.json`` (default
``reports/benchmarks/NAME/``), written atomically. Seeds still running when
``--timeout`` seconds have passed are reported as not finished.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import shlex
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

import ccm_casadi
from ccm_casadi import storage
from ccm_casadi.certificate import certify, robust_rate
from ccm_casadi.continuous_certificate import VerificationSettings
from ccm_casadi.engine import dask_client
from ccm_casadi.errors import command_status
from ccm_casadi.falsify import Falsifier
from ccm_casadi.interval import lower_text
from ccm_casadi.network import MetricNetwork
from ccm_casadi.rates import point_rates
from ccm_casadi.report import versions
from ccm_casadi.run import design_key, heldout_counts, resolve_scenario, training_settings
from ccm_casadi.scenario import load_scenario
from ccm_casadi.verify import _point_dict, centre_rates, rate_problem, verify

ROOT = Path(__file__).resolve().parents[1]
#: The grid ceiling of a constant metric on the paper example's boxes (issue 10's bar).
CONSTANT_METRIC_CEILING = 0.2125
#: A coordinate within this fraction of its box's width from a bound is "on the face".
FACE_TOL = 1e-6
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _design(scenario_path: str, seed: int, hessian: str | None = None):
    """``(scenario, training settings, network)`` of the single-seed design ``design.seed = seed``.

    Candidate seeds (``[design] seeds``) are dropped: the design key is then the
    one a scenario with ``seed = seed`` alone has (the pair each candidate is).
    ``hessian`` (``TrainingSettings.hessian``) replaces the scenario's, if given.
    """
    scenario = load_scenario(Path(scenario_path))
    extra = {"seeds": []} if hasattr(scenario, "seeds") else {}
    scenario = replace(scenario, seed=int(seed), **extra)
    tset = training_settings(scenario)
    if hessian is not None:
        tset = replace(tset, hessian=hessian)
    network = MetricNetwork.for_model(scenario.model, scenario.hidden_layers, scenario.m_floor)
    return scenario, tset, network


def _as_z(point: dict, *extra) -> np.ndarray:
    """``(x, u, r)`` of a point dict, then any ``extra`` coordinates (e.g. ``r̂``)."""
    parts = [point[k] for k in ("x", "u", "r")] + list(extra)
    return np.concatenate([np.asarray(p, float) for p in parts])


def _key(scenario_path: str, seed: int) -> str:
    """The design key (:func:`ccm_casadi.run.design_key`) of the scenario with this seed."""
    scenario, tset, network = _design(scenario_path, seed)
    return design_key(scenario, network, tset)


def _faces(values, box, name: str) -> list:
    """Names of the bounds of ``box`` that ``values`` sit on (e.g. ``"x2 = -0.1"``)."""
    out = []
    for i, (v, (lo, hi)) in enumerate(zip(values, box, strict=True)):
        tol = FACE_TOL * (hi - lo)
        for bound in (lo, hi):
            if abs(v - bound) <= tol:
                out.append(f"{name}{i + 1} = {bound:g}")
    return out


def analyse_point(model, network, weights, point: dict) -> dict:
    """Where a point lies and whether the metric's floor binds there.

    Parameters
    ----------
    model : Model
        The plant.
    network : MetricNetwork
        The architecture (gives ``m_floor``).
    weights : ndarray
        The pair's weights.
    point : dict
        ``x``, ``u``, ``r`` (and ``r_hat`` for the robust domain).

    Returns
    -------
    dict
        The successor, the faces of ``x``, ``x+``, ``u``, ``r`` and ``r̂`` the
        point is on, the eigenvalues of ``M(x, r̂)`` and ``M(x+, r̂)``, the rate,
        the floor's share of ``vᵀ M(x) v`` and ``wᵀ M(x+) w`` along the critical
        direction (``v`` the top generalised eigenvector, ``w = Φ v``; a share of 1
        means ``L Lᵀ`` contributes nothing there), and the rate at the same point
        with the same ``L`` and ``K`` and half the floor. Also ``|x+ − x|``, the
        eigenvalues of ``Φ = A + B K`` and ``1 − ρ(Φ)²``: where ``M(x+) = M(x)``
        (a fixed point, ``x+ = x``) every metric has ``λ_max(Φᵀ M Φ, M) ≥ ρ(Φ)²``,
        so the rate there is at most ``1 − ρ(Φ)²`` whatever ``M`` is (only ``K``
        can raise it); ``1 − ρ(A)²`` is the same with ``K = 0`` and
        ``1 − ‖Φ‖²`` the rate of the identity metric.
    """
    x, u, r = (np.asarray(point[k], float) for k in ("x", "u", "r"))
    q = np.asarray(point.get("r_hat", point["r"]), float)
    xn, A, B = (np.array(v) for v in model.linearisation(x, u, r))
    xn = xn.ravel()
    batch = network.batch(weights)
    M0, K = batch(x[None], q[None])
    M1, _ = batch(xn[None], q[None])
    M0, M1, K = M0[0], M1[0], K[0]
    Phi = A + B @ K
    Li = np.linalg.inv(np.linalg.cholesky(M0))
    lam, Y = np.linalg.eigh(Li @ Phi.T @ M1 @ Phi @ Li.T)
    v = Li.T @ Y[:, -1]                     # vᵀ M0 v = 1
    w = Phi @ v
    m = network.m_floor
    eye = np.eye(model.n)
    half = point_rates((M0 - 0.5 * m * eye)[None], (M1 - 0.5 * m * eye)[None], A[None],
                       B[None], K[None])[0]
    rho_phi = float(np.max(np.abs(np.linalg.eigvals(Phi))))
    rho_a = float(np.max(np.abs(np.linalg.eigvals(A))))
    return {
        "x_next": xn.tolist(),
        "faces_x": _faces(x, model.state_box, "x"),
        "faces_x_next": _faces(xn, model.state_box, "x+"),
        "faces_u": _faces(u, model.input_box, "u"),
        "faces_r": _faces(r, model.parameter_box, "r"),
        "faces_r_hat": (_faces(q, model.parameter_box, "r̂") if "r_hat" in point else []),
        "eig_M_x": np.linalg.eigvalsh(M0).tolist(),
        "eig_M_x_next": np.linalg.eigvalsh(M1).tolist(),
        "m_floor": m,
        "rate": float(1.0 - lam[-1]),
        "floor_share_x": float(m * (v @ v) / (v @ M0 @ v)),
        "floor_share_x_next": float(m * (w @ w) / (w @ M1 @ w)),
        "rate_half_floor": float(half),
        "step_norm": float(np.linalg.norm(xn - x)),
        "eig_Phi": [complex(e).real if abs(complex(e).imag) < 1e-14 else str(complex(e))
                    for e in np.linalg.eigvals(Phi)],
        "fixed_point_bound": 1.0 - rho_phi ** 2,
        "open_loop_bound": 1.0 - rho_a ** 2,
        "identity_metric_rate": float(1.0 - np.linalg.norm(Phi, 2) ** 2),
        "K": K.tolist(),
    }


def sample_domain(problem, rng, count: int) -> tuple:
    """Rates at ``count`` uniform domain points and ``count`` points with ``x+`` on a face.

    The face points take uniform ``(x, u, r[, r̂])`` and move ``u`` by the least-norm
    step that puts ``x+_i`` on a bound of the state box (``x+`` is affine in
    ``u``), a thin band that uniform points almost never hit. Points whose
    successor leaves ``X`` get no rate (:func:`ccm_casadi.verify.centre_rates`).

    Returns
    -------
    points : ndarray, shape (k, d)
        The points with a rate, lowest rate first.
    rates : ndarray, shape (k,)
    """
    D = problem.domain_box
    n, m, l = problem.n, problem.m, problem.l
    Z = rng.uniform(D[:, 0], D[:, 1], (2 * count, D.shape[0]))
    F = Z[count:]
    xn, _, B = (np.array(v) for v in problem.function("plant").map(count)(
        F[:, :n].T, F[:, n:n + m].T, F[:, n + m:n + m + l].T))
    xn, B = xn.T, B.reshape(n, count, m).transpose(1, 0, 2)
    X = problem.state_box
    face = rng.integers(0, 2 * n, count)                  # state i, lower or upper bound
    i, upper = face // 2, face % 2 == 1
    inset = 1e-12 * (X[:, 1] - X[:, 0])
    target = np.where(upper, X[i, 1] - inset[i], X[i, 0] + inset[i])
    row = B[np.arange(count), i]                           # (count, m): ∂x+_i/∂u
    gap = (target - xn[np.arange(count), i]) / np.maximum(np.sum(row * row, axis=1), 1e-300)
    U = problem.input_box
    F[:, n:n + m] = np.clip(F[:, n:n + m] + gap[:, None] * row, U[:, 0], U[:, 1])
    rates = centre_rates(problem, Z)
    ok = np.isfinite(rates)
    order = np.argsort(rates[ok], kind="stable")
    return Z[ok][order], rates[ok][order]


def polish(falsifier: Falsifier, problem, points: np.ndarray, count: int = 16) -> tuple:
    """IPOPT again from the ``count`` lowest points with their bound coordinates held fixed.

    An interior-point start on the box's bounds is pushed into the interior,
    so a minimum at a vertex of ``X × R`` (with ``x+`` on a face) can be left for
    another basin; holding the coordinates that sit on a bound keeps the search
    on that face. Uses the falsifier's NLP with ``lbx = ubx`` on those coordinates.

    Returns
    -------
    points : ndarray, shape (k, d)
        The polished points with a rate (successor in ``X``).
    rates : ndarray, shape (k,)
    """
    box = falsifier.box
    d, n = box.shape[0], problem.n
    tol = FACE_TOL * (box[:, 1] - box[:, 0])
    lbx0 = np.concatenate([box[:, 0], np.full(n, -np.inf)])
    ubx0 = np.concatenate([box[:, 1], np.full(n, np.inf)])
    found = []
    for z0 in points[:count]:
        low, high = np.abs(z0 - box[:, 0]) <= tol, np.abs(z0 - box[:, 1]) <= tol
        on = low | high
        if not on.any():
            continue
        z = np.where(low, box[:, 0], np.where(high, box[:, 1], z0))
        lbx, ubx = lbx0.copy(), ubx0.copy()
        lbx[:d][on], ubx[:d][on] = z[on], z[on]
        sol = falsifier.solver(x0=np.concatenate([z, falsifier._start_direction(z)]),
                               p=np.zeros(0), lbx=lbx, ubx=ubx, lbg=falsifier.lbg,
                               ubg=falsifier.ubg)
        found.append(falsifier._into_domain(np.array(sol["x"]).ravel()[:d]))
    if not found:
        return np.zeros((0, d)), np.zeros(0)
    pts = np.array(found)
    rates = centre_rates(problem, pts)
    ok = np.isfinite(rates)
    order = np.argsort(rates[ok], kind="stable")
    return pts[ok][order], rates[ok][order]


def falsify(model, network, weights, metric, robust: bool, seed: int, starts: int,
            extra=None, samples: int = 200_000) -> dict:
    """The worst rate found on one domain: a seeded sample, then the falsifier.

    The falsifier (:class:`ccm_casadi.falsify.Falsifier`) is started as in
    :mod:`ccm_casadi.continuous_certificate` (``starts`` seeded random points and
    the box vertices, which it adds itself) plus the ``extra`` points (e.g. the
    grid's lowest) and the 16 lowest points of :func:`sample_domain`. Every start
    is itself a domain point evaluated in floating point, so the result is at
    most the lowest start. The figure is sampled: an upper bound of the minimum.
    """
    t0 = time.perf_counter()
    problem = rate_problem(model, metric, robust=robust, network=network, weights=weights)
    D = problem.domain_box
    rng = np.random.default_rng(seed + (1 if robust else 0))
    seeds = [rng.uniform(D[:, 0], D[:, 1], (starts, D.shape[0]))]
    if extra is not None and len(extra):
        seeds.append(np.atleast_2d(np.asarray(extra, float))[:, :D.shape[0]])
    sample_points, sample_rates = sample_domain(problem, rng, samples)
    seeds.append(sample_points[:16])
    falsifier = Falsifier(model, metric, robust=robust)
    found = falsifier.search(np.vstack(seeds), problem)
    out = {"falsifier_worst": found.worst_rate, "starts": found.starts,
           "local_minima": int(found.rates.size),
           "sample": {"points": int(sample_rates.size), "requested": 2 * samples,
                      "worst": float(sample_rates[0]) if sample_rates.size else None},
           "polish": []}
    points, rates = found.points, found.rates
    for _ in range(3):                  # polish on the faces until it stops improving
        p_pts, p_rates = polish(falsifier, problem, points)
        out["polish"].append(float(p_rates[0]) if p_rates.size else None)
        if not p_rates.size or p_rates[0] >= rates[0]:
            break
        points = np.vstack([p_pts, points])
        rates = np.concatenate([p_rates, rates])
        order = np.argsort(rates, kind="stable")
        points, rates = points[order], rates[order]
    out.update(worst=float(rates[0]) if rates.size else float("inf"),
               point=_point_dict(problem, points[0]) if rates.size else {},
               seconds=time.perf_counter() - t0)
    if out["point"]:
        out["where"] = analyse_point(model, network, weights, out["point"])
    return out


def judge(scenario, tset, network, weights, starts: int, samples: int = 200_000) -> dict:
    """Held-out grid, robust grid and falsified rates of a pair (as ``run.py`` judges it)."""
    model = scenario.model
    t0 = time.perf_counter()
    batch = network.batch(weights)
    factor = int(scenario.training.get("certify_factor", 3))
    counts, robust_counts = heldout_counts(model, tset.resolved(model), factor)
    cert = certify(batch, model, scenario.beta, counts["x"], counts["u"], counts["r"])
    robust = robust_rate(batch, model, robust_counts["x"], robust_counts["u"],
                         robust_counts["r"])
    out = {"heldout": {
        "beta": cert.beta, "points": cert.points, "held": cert.held, "fraction": cert.fraction,
        "worst": cert.worst_rate, "worst_point": cert.worst_point, "excluded": cert.excluded,
        "counts": counts, "robust_grid_rate": robust.beta_robust,
        "robust_grid_points": robust.points, "robust_grid_worst_point": robust.worst_point,
        "robust_counts": robust_counts, "seconds": time.perf_counter() - t0}}
    # falsifier starts: run._verification_stage gives the grid's failures (rate ≤ β), and
    # none when every grid point holds; here the grid's 16 lowest points, failing or not
    metric = network.casadi_function(weights)
    lowest = cert.points_xur[np.argsort(cert.rates, kind="stable")[:16]]
    nominal = falsify(model, network, weights, metric, False, scenario.seed, starts, lowest,
                      samples)
    rw = robust.worst_point
    robust_extra = [_as_z(nominal["point"], nominal["point"]["r"])] if nominal["point"] else []
    if rw:
        robust_extra.append(np.concatenate([rw["x"], rw["u"], rw["r"], rw["r_hat"]]))
    out["falsified"] = {"nominal": nominal, "robust": falsify(
        model, network, weights, metric, True, scenario.seed, starts,
        np.array(robust_extra) if robust_extra else None, samples)}
    return out


def train_seed(scenario_path: str, seed: int, starts: int, samples: int = 200_000,
               hessian: str | None = None) -> dict:
    """The Dask task: train one seed's pair as ``run --retrain`` does, then judge it.

    The training is :func:`ccm_casadi.seeds.train_candidate`, the task
    ``run --retrain`` runs for each seed of ``[design] seeds`` (the same
    :func:`~ccm_casadi.training.train` call with the falsifier's counterexamples
    that ``run._train_pair`` makes for a single ``design.seed``). Its own
    ranking figures (the falsifier from random starts only) are kept as
    ``library_ranking``.

    Parameters
    ----------
    scenario_path : str
        The scenario file.
    seed : int
        The training seed (weights, check points, falsifier counterexamples).
    starts : int
        Random falsifier starts per domain.
    samples : int
        Uniform (and as many face) sample points per domain (:func:`sample_domain`).
    hessian : str, optional
        IPOPT's Hessian (``TrainingSettings.hessian``; default: the scenario's).

    Returns
    -------
    dict
        Training, held-out grid and falsifier figures, and the weights.
    """
    from ccm_casadi.seeds import train_candidate

    t_task = time.perf_counter()
    scenario, tset, network = _design(scenario_path, seed, hessian)
    t0 = time.perf_counter()
    cand = train_candidate(str(scenario.model_path), network, tset, int(seed), starts=starts)
    log = cand["log"]
    weights = np.asarray(cand["weights"], dtype=float)
    key = design_key(scenario, network, tset)
    out = {"seed": int(seed), "design_key": key,
           "weights_sha256": storage.weights_digest(weights, key),
           "weights": weights.tolist(), "training_seconds": log["seconds"],
           "candidate_task_seconds": time.perf_counter() - t0, "rounds": len(log["rounds"]),
           "round_budget": log["settings"].get("rounds"), "converged": bool(log["converged"]),
           "solver_status": log["solver_status"], "points": log["points"],
           "dropped": log["dropped"], "round_log": log["rounds"],
           "falsifier_log": log["falsifier"], "settings": log["settings"],
           "library_ranking": {"falsified_nominal": cand["falsified_nominal"],
                               "falsified_robust": cand["falsified_robust"]},
           "worker": {"pid": os.getpid(), **{v: os.environ.get(v) for v in _THREAD_VARS}}}
    if not np.all(np.isfinite(weights)):
        out["status"] = "failed: training produced non-finite weights"
        return out
    out.update(judge(scenario, tset, network, weights, starts, samples))
    out["task_seconds"] = time.perf_counter() - t_task
    return out


def judge_saved(scenario_path: str, weights_path: str, seed: int, starts: int,
                samples: int = 200_000) -> dict:
    """The Dask task judging a saved pair (the committed one) exactly as seed ``seed``'s."""
    scenario, tset, network = _design(scenario_path, seed)
    t0 = time.perf_counter()
    with np.load(weights_path, allow_pickle=False) as z:
        weights, key = np.array(z["weights"], float), str(z["key"])
    out = {"path": os.path.relpath(weights_path, ROOT), "design_key": key, "seed": int(seed),
           "weights": weights.tolist()}
    out.update(judge(scenario, tset, network, weights, starts, samples))
    out["task_seconds"] = time.perf_counter() - t0
    return out


def committed_seed(scenario_path: str, seeds) -> int | None:
    """The seed whose pair the committed ``reports/NAME/weights.npz`` is, if one of ``seeds``.

    Either its key is that seed's single-seed design key, or it is the key of the
    scenario as it stands (candidate seeds included) and its training log names
    the seed the run kept.
    """
    scenario = load_scenario(Path(scenario_path))
    folder = ROOT / "reports" / scenario.name
    if not (folder / "weights.npz").is_file():
        return None
    with np.load(folder / "weights.npz", allow_pickle=False) as z:
        key = str(z["key"])
    single = {_key(scenario_path, s): s for s in seeds}
    if key in single:
        return single[key]
    network = MetricNetwork.for_model(scenario.model, scenario.hidden_layers, scenario.m_floor)
    if key == design_key(scenario, network, training_settings(scenario)):
        try:
            seed = storage.read_json(folder / "training_log.json").get("seed")
        except ccm_casadi.CcmError:
            return None
        return seed if seed in seeds else None
    return None


def verify_nominal(scenario_path: str, rec: dict, boxes: int, client, say) -> dict:
    """Branch and bound of the nominal domain with ``boxes`` boxes (on ``client``)."""
    scenario, _, network = _design(scenario_path, rec["seed"])
    model = scenario.model
    weights = np.asarray(rec["weights"], float)
    metric = network.casadi_function(weights)
    settings = replace(VerificationSettings(seed=scenario.seed, **scenario.verification),
                       max_boxes=int(boxes), robust=False)
    problem = rate_problem(model, metric, robust=False, network=network, weights=weights)
    fal = rec["falsified"]["nominal"]
    upper = (fal["worst"], _as_z(fal["point"])) if fal["point"] else None
    t0 = time.perf_counter()
    res = verify(problem, tol=settings.tol, max_boxes=settings.max_boxes, batch=settings.batch,
                 chunk=settings.chunk, client=client, progress=say, upper=upper)
    out = dict(res.as_dict(), seconds_wall=time.perf_counter() - t0,
               settings=asdict(settings))
    if res.worst_point:   # once more from the verifier's worst box, as continuous_certificate
        again = Falsifier(model, metric).search(_as_z(res.worst_point)[None], problem)
        out["falsifier_from_worst_box"] = again.worst_rate
        if again.worst_rate < fal["worst"]:
            rec["falsified"]["nominal"].update(
                worst=again.worst_rate, point=again.worst_point,
                where=analyse_point(model, network, weights, again.worst_point),
                improved_by_verifier_restart=True)
    out["consistent"] = bool(res.verified_beta <= rec["falsified"]["nominal"]["worst"])
    return out


def _spread(values) -> dict | None:
    v = np.array([x for x in values if x is not None and np.isfinite(x)], float)
    if v.size == 0:
        return None
    return {"n": int(v.size), "min": float(v.min()), "max": float(v.max()),
            "mean": float(v.mean()), "std": float(v.std(ddof=0)),
            "range": float(v.max() - v.min())}


def _compare(committed: dict, rec: dict) -> dict:
    """How a seed's retrained weights compare with the committed pair's."""
    mine, theirs = np.asarray(rec["weights"], float), np.asarray(committed["weights"], float)
    return {"path": committed["path"], "identical": bool(np.array_equal(mine, theirs)),
            "max_abs_weight_difference": float(np.max(np.abs(mine - theirs)))}


def _fmt(v, digits=4) -> str:
    if v is None:
        return "–"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return f"{v:.{digits}f}"


def _vec(v, digits=3) -> str:
    return "(" + ", ".join(f"{a:.{digits}f}" for a in v) + ")"


def _point_text(p: dict) -> str:
    s = f"x = {_vec(p['x'])}, u = {_vec(p['u'])}, r = {_vec(p['r'])}"
    if "r_hat" in p:
        s += f", r̂ = {_vec(p['r_hat'])}"
    return s


def markdown(doc: dict) -> str:
    """The Markdown report of a study (see :func:`main`), from ``seed_study.md.in``."""
    runs = [r for r in doc["seeds"] if "falsified" in r]
    c = doc.get("committed")
    located = runs + ([dict(c, seed="committed")] if c and "falsified" in c else [])
    v, m = doc["versions"], doc["machine"]
    template = (Path(__file__).parent / "seed_study.md.in").read_text(encoding="utf-8")
    return template.format(
        scenario=doc["scenario"], command=doc["command"], seed_list=doc["seed_list"],
        hessian=doc.get("hessian", "gauss-newton"), workers=doc["workers"],
        cluster=doc["cluster"], v_ccm=v["ccm_casadi"], v_casadi=v["casadi"],
        v_numpy=v["numpy"], v_dask=v["dask"], platform=m["platform"],
        cpu_count=m["cpu_count"], load=m["load_average_start"],
        wall=f"{doc['wall_seconds']:.0f}", beta=doc["beta"], starts=doc["falsifier_starts"],
        samples=doc["samples"], m_floor=doc["m_floor"], table=_seed_table(doc),
        spread=_spread_rows(doc), findings=_lines(f"- {t}" for t in doc["findings"]),
        where=_where_rows(located), timings=_timing_lines(runs), how=_how_lines(located))


def _lines(rows) -> str:
    """Each row followed by a newline (nothing for no rows: an empty section adds no line)."""
    return "".join(f"{row}\n" for row in rows)


def _seed_table(doc: dict) -> str:
    """One row per seed (and the committed pair's), a verified column when any was run."""
    ceiling = doc["ceiling"]
    verified = any("verified" in r for r in doc["seeds"] if "falsified" in r)
    head = ("| seed | training s | rounds | converged | held-out fraction | held-out worst | "
            "robust grid β_ℓ | ranking nominal / robust | falsified nominal | falsified robust |")
    rule = "|---|---|---|---|---|---|---|---|---|---|"
    if verified:
        head += " verified nominal (boxes, stopped) |"
        rule += "---|"
    head += f" falsified ≥ {ceiling}? |"
    rule += "---|"
    lines = [head, rule]
    for r in doc["seeds"]:
        if "falsified" not in r:
            lines.append(f"| {r['seed']} | {r.get('status', 'error')} |" + " |" * (
                9 + verified))
            continue
        h, f = r["heldout"], r["falsified"]
        row = (f"| {r['seed']} | {r['training_seconds']:.0f} | {r['rounds']}/"
               f"{r['round_budget']} | {'yes' if r['converged'] else 'no'} | "
               f"{100 * h['fraction']:.3f}% | {_fmt(h['worst'])} | "
               f"{_fmt(h['robust_grid_rate'])} | "
               f"{_fmt(r['library_ranking']['falsified_nominal'])} / "
               f"{_fmt(r['library_ranking']['falsified_robust'])} | "
               f"{_fmt(f['nominal']['worst'])} | {_fmt(f['robust']['worst'])} |")
        if verified:
            v = r.get("verified")
            row += (f" {lower_text(v['verified_beta'])} ({v['boxes']}, {v['stopped']}) |" if v
                    else " – |")
        row += f" {'yes' if f['nominal']['worst'] >= ceiling else 'no'} |"
        lines.append(row)
    c = doc.get("committed")
    if c and "falsified" in c:
        h, f = c["heldout"], c["falsified"]
        lines.append(
            f"| committed `{c['path']}` (seed {c['seed']}, judged here) | – | – | – | "
            f"{100 * h['fraction']:.3f}% | {_fmt(h['worst'])} | {_fmt(h['robust_grid_rate'])} | "
            f"– | {_fmt(f['nominal']['worst'])} | {_fmt(f['robust']['worst'])} |"
            + (" – |" if verified else "")
            + f" {'yes' if f['nominal']['worst'] >= ceiling else 'no'} |")
    return "\n".join(lines)


def _spread_rows(doc: dict) -> str:
    """The spread table's rows; verified figures are lower bounds, written rounded down."""
    rows = []
    for name, s in doc["spread"].items():
        if s:
            low = lower_text if name.startswith("verified") else _fmt
            rows.append(f"| {name} | {s['n']} | {low(s['min'])} | {low(s['max'])} | "
                        f"{s['mean']:.4f} | {s['std']:.4f} | {s['range']:.4f} |")
    return _lines(rows)


def _where_rows(located: list) -> str:
    """Where each pair's falsified minimum lies: one row per pair and domain."""
    rows = []
    for r in located:
        for dom in ("nominal", "robust"):
            f = r["falsified"][dom]
            w = f.get("where")
            if not w:
                continue
            rows.append(
                f"| {r['seed']} | {dom} | {f['worst']:.4f} | {_point_text(f['point'])} | "
                f"{', '.join(w['faces_x']) or '–'} | {', '.join(w['faces_x_next']) or '–'} | "
                f"{', '.join(w['faces_u'] + w['faces_r'] + w['faces_r_hat']) or '–'} | "
                f"{_vec(w['eig_M_x'], 4)} | {_vec(w['eig_M_x_next'], 4)} | "
                f"{w['floor_share_x']:.3f} / {w['floor_share_x_next']:.3f} | "
                f"{w['rate_half_floor']:.4f} | {w['step_norm']:.2e} | "
                f"{w['fixed_point_bound']:.4f} | {w['open_loop_bound']:.4f} | "
                f"{w['identity_metric_rate']:.4f} |")
    return _lines(rows)


def _timing_lines(runs: list) -> str:
    """Per seed: training, grids, falsifier and task seconds, points and last status."""
    lines = []
    for r in runs:
        f = r["falsified"]
        lines.append(f"- seed {r['seed']}: {r['training_seconds']:.1f} / "
                     f"{r['heldout']['seconds']:.1f} / {f['nominal']['seconds']:.1f} + "
                     f"{f['robust']['seconds']:.1f} / {r['task_seconds']:.1f}; "
                     f"{r['points']} training points at the end, last IPOPT status "
                     f"{r['solver_status']}" + (
                         f"; verification {r['verified']['seconds_wall']:.1f}"
                         if "verified" in r else ""))
    return _lines(lines)


def _how_lines(located: list) -> str:
    """Per pair and domain: the sample's, the falsifier's and the polished worst rate."""
    lines = []
    for r in located:
        for dom in ("nominal", "robust"):
            f = r["falsified"][dom]
            lines.append(f"- seed {r['seed']}, {dom}: {_fmt(f['sample']['worst'])} "
                         f"({f['sample']['points']} sample points with x+ in X) / "
                         f"{_fmt(f['falsifier_worst'])} ({f['starts']} starts) / "
                         f"{_fmt(f['worst'])}")
    return _lines(lines)


def findings(doc: dict) -> list:
    """Plain sentences about the study, computed from its numbers."""
    ceiling, out = doc["ceiling"], []
    runs = [r for r in doc["seeds"] if "falsified" in r]
    missing = [r for r in doc["seeds"] if "falsified" not in r]
    if missing:
        out.append("Did not finish: " + "; ".join(
            f"seed {r['seed']} ({r.get('status')})" for r in missing) + ".")
    if not runs:
        return out
    out += _ceiling_sentences(runs, ceiling)
    out += _ranking_sentence(runs)
    verified = [r for r in runs if "verified" in r]
    if verified:
        ok = [r["seed"] for r in verified if r["verified"]["verified_beta"] >= ceiling]
        out.append(f"Verified nominal β ≥ {ceiling} for seed(s) {ok or 'none'} with the box "
                   f"budget {doc['verify_boxes']}.")
    else:
        out.append("No verification was run (no --verify-boxes); the falsified figures are "
                   "upper bounds only.")
    out += _where_sentences(runs, ceiling)
    out += _committed_sentence(runs, doc.get("committed"))
    threads = {tuple(sorted((r.get("worker") or {}).items())) for r in runs}
    envs = sorted({f"{k}={v}" for t in threads for k, v in t if k != "pid"})
    out.append("The training tasks ran in Dask worker processes with " + ", ".join(envs) +
               " (a shell's `run --retrain` may use more BLAS threads).")
    return out


def _ceiling_sentences(runs: list, ceiling: float) -> list:
    """Which seeds' falsified worst nominal rate lies below, or reaches, the ceiling."""
    out = []
    below = [r["seed"] for r in runs if r["falsified"]["nominal"]["worst"] < ceiling]
    reach = [r["seed"] for r in runs if r["falsified"]["nominal"]["worst"] >= ceiling]
    if below:
        out.append(
            f"The falsified worst nominal rate is below {ceiling} for seed(s) {below}: at those "
            f"points the pair contracts at less than {ceiling}, so no verifier can prove "
            f"β ≥ {ceiling} for these pairs (issue 10's three-seed target is not met by them).")
    if reach:
        out.append(f"Seed(s) {reach} have a falsified worst nominal rate ≥ {ceiling}; only a "
                   "verified bound can confirm that the true minimum is.")
    return out


def _ranking_sentence(runs: list) -> list:
    """How the run's ranking figure compares with the worst rates found here."""
    over = [(r["seed"], r["library_ranking"]["falsified_nominal"] - r["falsified"]["nominal"]
             ["worst"]) for r in runs if "library_ranking" in r]
    if not over:
        return []
    best_rank = max(runs, key=lambda r: (r["library_ranking"]["falsified_nominal"], -r["seed"]))
    best_here = max(runs, key=lambda r: (r["falsified"]["nominal"]["worst"], -r["seed"]))
    return [
        "The figure `run` ranks candidate seeds by (falsifier from random starts and box "
        "vertices only) is above the worst rate found here by " + ", ".join(
            f"{d:+.4f} (seed {s})" for s, d in over) +
        f"; it {'picks the same seed' if best_rank is best_here else 'picks another seed'}"
        f" (seed {best_rank['seed']}; best here: seed {best_here['seed']})."]


def _where_sentences(runs: list, ceiling: float) -> list:
    """Where the worst points lie, per domain, and what limits each nominal minimum."""
    out, faces = [], {}
    for r in runs:
        for dom in ("nominal", "robust"):
            w = r["falsified"][dom].get("where")
            if w:
                faces.setdefault(dom, []).append(
                    f"seed {r['seed']}: x on {', '.join(w['faces_x']) or 'no face'}, x+ on "
                    f"{', '.join(w['faces_x_next']) or 'no face'}, |x+ − x| = "
                    f"{w['step_norm']:.1e}; λ(M(x)) = {_vec(w['eig_M_x'], 4)}, λ(M(x+)) = "
                    f"{_vec(w['eig_M_x_next'], 4)} (floor {w['m_floor']}), floor share at "
                    f"x / x+ {w['floor_share_x']:.2f} / {w['floor_share_x_next']:.2f}; "
                    f"1 − ρ(Φ)² = {w['fixed_point_bound']:.4f}")
    for dom, items in faces.items():
        out.append(f"Worst {dom} points — " + "; ".join(items) + ".")
    for r in runs:
        w = r["falsified"]["nominal"].get("where")
        if w:
            out.append(f"Seed {r['seed']}, nominal minimum: " + _floor_sentence(w, ceiling))
    return out


def _committed_sentence(runs: list, committed: dict | None) -> list:
    """The committed pair against the same seed retrained here (when it is one of them)."""
    if not (committed and "falsified" in committed):
        return []
    mine = next((r for r in runs if r.get("committed_pair")), None)
    if mine is None:
        return []
    c = mine["committed_pair"]
    gap = mine["falsified"]["nominal"]["worst"] - committed["falsified"]["nominal"]["worst"]
    return [
        f"The committed pair ({committed['path']}) is seed {mine['seed']}'s; "
        f"retrained here it is {'identical' if c['identical'] else 'not identical'} "
        f"(largest weight difference {c['max_abs_weight_difference']:.3g}). Judged the "
        f"same way: committed held-out worst {committed['heldout']['worst']:.4f}, "
        f"falsified {committed['falsified']['nominal']['worst']:.4f} / "
        f"{committed['falsified']['robust']['worst']:.4f}; retrained "
        f"{mine['heldout']['worst']:.4f}, {mine['falsified']['nominal']['worst']:.4f} / "
        f"{mine['falsified']['robust']['worst']:.4f} (nominal difference {gap:+.4f})."]


#: Thresholds of the plain-language classification of a worst point (interpretation only).
NEAR_FIXED_STEP = 1e-2
FLOOR_DOMINATED_SHARE = 0.9


def _floor_sentence(w: dict, ceiling: float) -> str:
    """Whether the floor or the gain caps the rate at a worst point (see :func:`analyse_point`)."""
    parts = []
    if w["step_norm"] <= NEAR_FIXED_STEP:
        parts.append(
            f"x+ ≈ x (|x+ − x| = {w['step_norm']:.1e}), so M(x+) ≈ M(x) and no metric can give "
            f"more than about 1 − ρ(Φ)² = {w['fixed_point_bound']:.4f} there with this K" + (
                f", which is below {ceiling}: the gain K, not the metric or its floor, keeps "
                f"this pair below {ceiling} at that point" if w["fixed_point_bound"] < ceiling
                else f" (≥ {ceiling})"))
    share = min(w["floor_share_x"], w["floor_share_x_next"])
    if share >= FLOOR_DOMINATED_SHARE:
        parts.append(
            f"M sits at its floor there (λ(M(x)) = {_vec(w['eig_M_x'], 4)}, floor share ≥ "
            f"{share:.2f}: L Lᵀ ≈ 0, M ≈ {w['m_floor']} I), so the rate is close to the identity "
            f"metric's 1 − ‖Φ‖² = {w['identity_metric_rate']:.4f}; halving the floor with the "
            f"same L, K gives {w['rate_half_floor']:.4f} (the floor is active but not what "
            "caps the rate)" if w["rate_half_floor"] <= w["rate"] else
            f"M sits at its floor there (floor share ≥ {share:.2f}); halving the floor with the "
            f"same L, K raises the rate to {w['rate_half_floor']:.4f}: the floor limits it")
    else:
        parts.append(f"M is not at its floor there (floor share {share:.2f}, λ(M(x)) = "
                     f"{_vec(w['eig_M_x'], 4)})")
    return "; ".join(parts) + "."


def _arguments(argv) -> tuple:
    """The parsed command line and its seeds (distinct integers ≥ 0)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper_example")
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated seeds")
    ap.add_argument("--workers", type=int, default=2, help="local cluster workers")
    ap.add_argument("--scheduler", default=None, help="address of an existing Dask scheduler")
    ap.add_argument("--verify-boxes", type=int, default=None,
                    help="also verify the nominal rate with this box budget")
    ap.add_argument("--starts", type=int, default=48, help="random falsifier starts per domain")
    ap.add_argument("--samples", type=int, default=200_000,
                    help="uniform (and as many face) sample points per domain")
    ap.add_argument("--timeout", type=float, default=3600.0,
                    help="seconds to wait for the training tasks in all")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--hessian", default=None, choices=("gauss-newton", "limited-memory"),
                    help="IPOPT's Hessian in training (default: the scenario's); results "
                         "go to seed_study_HESSIAN.md/json")
    ap.add_argument("--no-committed", action="store_true",
                    help="do not judge the committed pair of the same design")
    args = ap.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        seeds = []
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        ap.error("--seeds must be distinct integers ≥ 0")
    if args.workers < 1 and not args.scheduler:   # no worker would ever take a seed's task
        ap.error(f"--workers must be at least 1, got {args.workers}")
    if not args.timeout > 0:
        ap.error(f"--timeout must be a positive number of seconds, got {args.timeout}")
    return args, seeds


def _train_all(client, path: str, scenario, seeds: list, args, t0: float) -> tuple:
    """Every seed's task and the committed pair's judgement: ``(records, committed)``."""
    from distributed import TimeoutError as DaskTimeout
    from distributed import as_completed

    records = {s: {"seed": s, "status": "timed out"} for s in seeds}
    futures = {client.submit(train_seed, path, s, args.starts, args.samples, args.hessian,
                             key=f"bench-seed-{s}", pure=False): s for s in seeds}
    # the committed pair, if it is one of these seeds' pairs: judged the same way
    c_seed = None if args.no_committed or args.hessian else committed_seed(path, seeds)
    committed_future = None if c_seed is None else client.submit(
        judge_saved, path, str(ROOT / "reports" / scenario.name / "weights.npz"), c_seed,
        args.starts, args.samples, key="bench-committed", pure=False)
    try:
        for fut in as_completed(list(futures), timeout=args.timeout):
            s = futures[fut]
            try:
                records[s] = fut.result()
            except Exception as exc:   # a failed seed is reported, not hidden
                records[s] = {"seed": s, "status": f"failed: {type(exc).__name__}: {exc}"}
                continue
            r = records[s]
            print(f"seed {s}: {r['training_seconds']:.0f} s, {r['rounds']} rounds, "
                  f"held-out worst {r['heldout']['worst']:.4f}, falsified "
                  f"{r['falsified']['nominal']['worst']:.4f} / "
                  f"{r['falsified']['robust']['worst']:.4f}", flush=True)
    except DaskTimeout:
        print(f"timeout after {args.timeout:.0f} s; unfinished seeds are reported as such",
              flush=True)
        client.cancel([f for f in futures if not f.done()])
    committed = None
    if committed_future is not None:
        try:
            committed = committed_future.result(
                timeout=max(1.0, args.timeout - (time.perf_counter() - t0)))
        except DaskTimeout:
            committed = {"status": "timed out"}
        except Exception as exc:
            committed = {"status": f"failed: {type(exc).__name__}: {exc}"}
    return records, committed


def _spreads(runs: list, verified: bool) -> dict:
    """:func:`_spread` of each figure over the seeds that finished."""
    spread = {
        "training seconds": _spread([r["training_seconds"] for r in runs]),
        "rounds": _spread([r["rounds"] for r in runs]),
        "held-out fraction": _spread([r["heldout"]["fraction"] for r in runs]),
        "held-out worst": _spread([r["heldout"]["worst"] for r in runs]),
        "robust grid β_ℓ": _spread([r["heldout"]["robust_grid_rate"] for r in runs]),
        "falsified nominal": _spread([r["falsified"]["nominal"]["worst"] for r in runs]),
        "falsified robust": _spread([r["falsified"]["robust"]["worst"] for r in runs])}
    if verified:
        spread["verified nominal"] = _spread([r["verified"]["verified_beta"] for r in runs])
    return spread


def _environment(workers: int, cluster: str, load_start) -> dict:
    """Versions and machine of the study (its report's header)."""
    return {"workers": workers, "cluster": cluster, "versions": versions("dask"),
            "machine": {"platform": platform.platform(), "processor": platform.processor(),
                        "cpu_count": os.cpu_count(),
                        "load_average_start": (None if load_start is None else
                                               [round(v, 2) for v in load_start])}}


def main(argv=None) -> int:
    """Command line of the study (see the module docstring)."""
    args, seeds = _arguments(argv)
    path = str(resolve_scenario(args.scenario)) if not args.scenario.endswith(".toml") \
        else args.scenario
    scenario = load_scenario(Path(path))
    out_dir = args.out or ROOT / "reports" / "benchmarks" / scenario.name
    stem = "seed_study" + (f"_{args.hessian}" if args.hessian else "")
    storage.check_replaceable(out_dir / f"{stem}.md", title="# Seed study")
    storage.check_replaceable(out_dir / f"{stem}.json", keys=("scenario", "seed_list"))
    out_dir.mkdir(parents=True, exist_ok=True)
    command = "python " + " ".join(shlex.quote(a) for a in [
        os.path.relpath(sys.argv[0]) if argv is None else "benchmarks/bench_seeds.py",
        *(sys.argv[1:] if argv is None else argv)])
    load_start = os.getloadavg() if hasattr(os, "getloadavg") else None
    t0 = time.perf_counter()
    with dask_client(args.scheduler, args.workers) as client:
        workers = len(client.scheduler_info()["workers"])
        print(f"{len(seeds)} seeds on {workers} Dask worker(s)", flush=True)
        records, committed = _train_all(client, path, scenario, seeds, args, t0)
        if args.verify_boxes:
            for s in seeds:
                if "falsified" in records[s]:
                    print(f"seed {s}: verifying the nominal rate ({args.verify_boxes} boxes)",
                          flush=True)
                    records[s]["verified"] = verify_nominal(path, records[s], args.verify_boxes,
                                                            client, print)
    wall = time.perf_counter() - t0
    runs = [records[s] for s in seeds if "falsified" in records[s]]
    for r in runs:
        r["committed_pair"] = (_compare(committed, r) if committed and "weights" in committed
                               and committed["seed"] == r["seed"] else None)
    doc = {"scenario": scenario.name, "command": command, "seed_list": seeds,
           "beta": scenario.beta, "beta_relaxed": scenario.beta_relaxed,
           "ceiling": CONSTANT_METRIC_CEILING, "m_floor": scenario.m_floor,
           "falsifier_starts": args.starts, "samples": args.samples,
           "verify_boxes": args.verify_boxes,
           **_environment(workers, args.scheduler or "local cluster, 1 thread each",
                          load_start),
           "wall_seconds": wall, "spread": _spreads(runs, bool(args.verify_boxes)),
           "seeds": [records[s] for s in seeds], "committed": committed}
    doc["hessian"] = args.hessian or training_settings(scenario).hessian
    doc["findings"] = findings(doc)
    storage.write_json(out_dir / f"{stem}.json", doc)
    storage.write_text(out_dir / f"{stem}.md", markdown(doc))
    print(f"wrote {out_dir / stem}.md and {stem}.json ({wall:.0f} s)", flush=True)
    return 0 if len(runs) == len(seeds) else 1


if __name__ == "__main__":
    sys.exit(command_status(main))
