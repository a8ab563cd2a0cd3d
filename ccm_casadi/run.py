"""Command line: run a scenario end to end and write its report.

``python -m ccm_casadi.run NAME`` runs ``problems/NAME.toml`` of the working
directory or, if there is none, the scenario ``NAME`` shipped with the package
(:func:`~ccm_casadi.scenario.resolve_scenario`), and writes ``reports/NAME/``
under the working directory; ``python -m ccm_casadi.run path/to/file.toml``
runs any scenario file. A shipped scenario reuses the pair and verification
shipped with it (:func:`~ccm_casadi.scenario.shipped_reports`, read only). The
stages are: load and validate the scenario; train the parameter-dependent
metric (or reuse the saved one); certify it on a held-out grid; compute the
robust rate of Proposition 1; compute the common-metric baseline; run the
closed loops (estimator on, estimator off, common metric); export the
controller as C; write ``report.md``, the figures and ``summary.json``.

Everything is written into a temporary folder beside the output folder and
moved into place at the end, so an interrupted or failed run leaves no partial
output. Errors in the input give one line on stderr and exit status 2.

Files (see :mod:`ccm_casadi.storage`): an existing output folder is replaced
only if it is a report folder this package wrote and holds nothing else, and
that is checked before any work; a lock file beside it refuses a second run
on it, and a file at the lock's or the checkpoint's path that is not the
package's is refused, never replaced; cached files are written atomically
and an unreadable one is skipped with a warning; Ctrl-C and SIGTERM keep the
training checkpoint (the whole training state), remove the temporary folder
and exit with 130 and 143.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import inspect
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from . import __version__, run_cache, storage
from .certificate import box_grid, certify, grid_product, heldout_axis, robust_rate
from .closed_loop import estimator_settings, simulate_scenario
from .errors import CacheError, CcmError, ModelError, SolverError
from .geodesic import GeodesicController, GeodesicSettings
from .interval import lower_text
from .network import MetricNetwork
from .pair import plant_arrays
from .reference import ReferenceGenerator, ReferenceSettings
from .scenario import (  # noqa: F401 (resolve_scenario: old import path)
    Scenario,
    bundled_scenarios,
    load_scenario,
    resolve_scenario,
    shipped_reports,
)
from .training import TrainingSettings, train
from .verify import VERIFIER_VERSION

__all__ = ["main", "resolve_scenario", "design_key", "training_settings", "run_scenario"]

#: Part of the cache key: bump when the training code changes what a design produces.
#: 3: every BLAS on one thread, CasADi's OpenBLAS included (in-process trainings had run
#: MUMPS on the machine's cores), and the verifier asked before training stops.
#: 4: a solve stops once every training point is satisfied (λ_min(Ω) ≥ ε, was 1.9 ε), each
#: distinct (x, r̂) is evaluated once, and MUMPS factorises without pivoting.
TRAINING_FORMAT = 4
# Online solvers of the closed loops: compiled Newton kernels with IPOPT as their fallback.
ONLINE_SOLVER = "newton"


def training_settings(scenario: Scenario) -> TrainingSettings:
    """Training settings of a scenario: its design plus its ``[training]`` table.

    Parameters
    ----------
    scenario : Scenario
        The scenario.

    Returns
    -------
    TrainingSettings
    """
    extra = dict(scenario.training)
    extra.pop("certify_factor", None)
    return TrainingSettings(beta=scenario.beta, beta_relaxed=scenario.beta_relaxed,
                            seed=scenario.seed, **extra)


def design_key(scenario: Scenario, network: MetricNetwork, settings: TrainingSettings) -> str:
    """Hash of everything the trained pair depends on.

    Parameters
    ----------
    scenario : Scenario
        Gives the model source and boxes.
    network : MetricNetwork
        Architecture.
    settings : TrainingSettings
        Rates, grid, budget, seed.

    Returns
    -------
    str
        Hex SHA-256 of the model source, the boxes, the architecture, the
        training settings and, when training asks the verifier, its version.
    """
    m = scenario.model
    blob = json.dumps({
        "model": m.source_hash, "boxes": [m.state_box.tolist(), m.input_box.tolist(),
                                          m.parameter_box.tolist()],
        "network": {"sizes": network.sizes, "m_floor": network.m_floor},
        # a setting left at None means "as before the setting existed": not in the key
        "training": {k: v for k, v in asdict(settings).items() if v is not None},
        "format": TRAINING_FORMAT,
        # n > 2: the λ_min hinge that replaced the minors' (training.py); n ≤ 2 trains as before
        **({"hinge": "lambda_min"} if m.n > 2 else {}),
        # the verifier in the loop adds counterexamples: a new verifier may train another pair
        **({"verifier": VERIFIER_VERSION} if settings.resolved(m).verifier_boxes else {}),
        # candidate seeds (the run keeps the best of them): not in the key when there are none
        **({"seeds": list(scenario.seeds)} if scenario.seeds else {})}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


#: Point budgets of the sampled grids a run evaluates. They are a little above the
#: paper example's grids (256 000 held-out points: 16² states × 10 inputs × 10²
#: parameters; 1 600 000 robust points: 16² × 10 × 5² × 5²), which they leave as
#: they were; a plant with more dimensions gets coarser axes instead of a grid
#: that grows as a power of them (a 3-state, 2-input plant had 6.6 M held-out points).
HELDOUT_POINTS = 300_000
ROBUST_POINTS = 2_000_000
#: LMI points (states × inputs × parameters, counted as if the parameter box were
#: gridded) of the common-metric SDPs for n = 2, where the defaults give exactly
#: 15² × 2 × 5²; for n states the budget is scaled by (2 / n)³, as an SDP's cost
#: grows with the number of LMIs and about the cube of their size 2 n.
SDP_POINTS = 11_250


def _next_lower(count: int, lowest: int, train) -> int | None:
    """The next count below ``count`` allowed on an axis (None when there is none)."""
    for c in range(count - 1, lowest - 1, -1):
        if train is None or train <= 1 or math.gcd(c - 1, int(train) - 1) == 1:
            return c
    return None


def fit_counts(axes, budget: float) -> list:
    """Points per direction of a product grid that holds at most ``budget`` points.

    Starting from the given counts, the largest count (the first axis on a tie)
    is lowered to its next allowed value until the grid fits or no axis can be
    lowered; counts within the budget are kept as they are. On an axis with a
    training count ``t`` only counts ``c`` with ``gcd(c − 1, t − 1) = 1`` are
    allowed, so a held-out axis still shares no interior node with training.

    Parameters
    ----------
    axes : sequence of tuple
        ``(count, dims, lowest, train)`` per axis: the count wanted, the number
        of directions that share it (the grid has ``count ** dims`` values on
        the axis), the smallest count allowed and the training count (or None).
    budget : float
        Largest number of grid points.

    Returns
    -------
    list of int
        The counts, one per axis.
    """
    counts = [int(a[0]) for a in axes]
    dims = [int(a[1]) for a in axes]
    while math.prod(c ** d for c, d in zip(counts, dims, strict=True)) > budget:
        for i in sorted(range(len(axes)), key=lambda i: (-counts[i], i)):
            lower = _next_lower(counts[i], axes[i][2], axes[i][3]) if dims[i] else None
            if lower is not None:
                counts[i] = lower
                break
        else:
            break
    return counts


def heldout_counts(model, sizes: TrainingSettings, factor: int = 3) -> tuple:
    """Axes of the held-out certificate grid and of the robust-rate grid.

    Each axis is ``heldout_axis(training count, factor)`` (the robust grid's
    parameters: ``max(3, robust_r_count + 2)`` per direction, for both ``r̂``
    and ``r``), lowered by :func:`fit_counts` to fit :data:`HELDOUT_POINTS`
    and :data:`ROBUST_POINTS`.

    Parameters
    ----------
    model : Model
        The plant (its dimensions ``n``, ``m``, ``l``).
    sizes : TrainingSettings
        Resolved training settings (no size left at None).
    factor : int
        Density factor of the held-out axes.

    Returns
    -------
    counts, robust_counts : dict
        ``{"x": …, "u": …, "r": …}`` points per direction of each grid.
    """
    n, m, l = model.n, model.m, model.l
    x, u, r = (heldout_axis(c, factor) for c in (sizes.x_count, sizes.u_count, sizes.r_count))
    cx, cu, cr = fit_counts([(x, n, 2, sizes.x_count), (u, m, 2, sizes.u_count),
                             (r, l, 2, sizes.r_count)], HELDOUT_POINTS)
    rx, ru, rr = fit_counts([(x, n, 2, sizes.x_count), (u, m, 2, sizes.u_count),
                             (max(3, sizes.robust_r_count + 2), 2 * l, 3, None)], ROBUST_POINTS)
    return {"x": cx, "u": cu, "r": cr}, {"x": rx, "u": ru, "r": rr}


def common_metric_settings(model):
    """Settings of the common-metric SDPs: the defaults with a lattice sized for the plant.

    The state lattice and the parameter grid are lowered by :func:`fit_counts`
    to fit :data:`SDP_POINTS` ``· (2 / n)³`` LMI points; for two states the
    defaults are kept.

    Parameters
    ----------
    model : Model
        The plant.

    Returns
    -------
    CommonMetricSettings
    """
    from .common_metric import CommonMetricSettings

    d = CommonMetricSettings()
    x, _, r = fit_counts([(d.x_count, model.n, 2, None), (d.u_count, model.m, d.u_count, None),
                          (d.r_count, model.l, 2, None)], SDP_POINTS * (2 / model.n) ** 3)
    return replace(d, x_count=x, r_count=r)


def _grids(model, tset: TrainingSettings, factor: int) -> list:
    """``(name, X, U, R)`` of the grids the run evaluates the dynamics on."""
    if hasattr(tset, "resolved"):  # sizes left at None are derived from the plant
        tset = tset.resolved(model)
    xb, ub, rb = model.state_box, model.input_box, model.parameter_box
    counts, robust = heldout_counts(model, tset, factor)
    specs = [("the training grid", tset.x_count, tset.u_count, tset.r_count),
             ("the robust training grid", tset.robust_x_count, tset.u_count,
              tset.robust_r_count),
             ("the held-out certificate grid", counts["x"], counts["u"], counts["r"]),
             ("the robust-rate grid", robust["x"], robust["u"], robust["r"])]
    return [(name, *grid_product(box_grid(xb, cx), box_grid(ub, cu), box_grid(rb, cr)))
            for name, cx, cu, cr in specs]


def _check_dynamics(scenario: Scenario, tset: TrainingSettings) -> None:
    """ModelError naming the first grid point where f, g, A or B is not finite."""
    factor = int(scenario.training.get("certify_factor", 3))
    for name, X, U, R in _grids(scenario.model, tset, factor):
        try:
            scenario.model.check_finite(X, U, R, where=name)
        except ModelError as exc:
            raise ModelError(f"{scenario.model_path}: {exc}") from None


#: Signals received by the handlers :func:`main` installs (SIGINT, SIGTERM).
_SIGNALLED = []


def _on_signal(signum, frame):
    _SIGNALLED.append(signum)
    raise KeyboardInterrupt


def _signal_in_finaliser_hook(previous):
    """``sys.unraisablehook`` that drops the KeyboardInterrupt of a signal in a finaliser.

    A signal that lands while Python runs a finaliser or a weak reference's
    callback raises there, where the exception cannot propagate: Python prints
    it as "Exception ignored in …" with a traceback. The signal is recorded in
    ``_SIGNALLED`` and the run stops at its next check, so the print is noise.
    Anything else goes to ``previous``.
    """
    def hook(unraisable):
        if isinstance(unraisable.exc_value, KeyboardInterrupt) and _SIGNALLED:
            return
        previous(unraisable)
    return hook


def _raise_if_signalled():
    """Stop if a signal arrived whose KeyboardInterrupt something swallowed."""
    if _SIGNALLED:
        raise KeyboardInterrupt


@contextlib.contextmanager
def _signals_deferred():
    """Hold SIGINT and SIGTERM until the block has finished (a file write, a cleanup)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending = []
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in old:
        signal.signal(s, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
        if pending:
            handler = old[pending[0]]
            if callable(handler):
                handler(pending[0], None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(pending[0])


def _warn(line):
    print(f"warning: {line}", file=sys.stderr)


def _train_kwargs(state):
    """How to hand a checkpoint's state to :func:`train` (whole state if it takes one)."""
    if state is None:
        return {}
    if "initial_state" in inspect.signature(train).parameters:
        return {"initial_state": state}
    return {"initial_weights": state["weights"]}


def _say(progress, line):
    if progress is not None:
        progress(line)


@dataclass
class _Run:
    """What every stage of :func:`run_scenario` reads: the scenario, folders, design, output."""

    scenario: Scenario
    out: Path
    tmp: Path
    tset: TrainingSettings
    network: MetricNetwork
    key: str
    progress: object
    warn: object
    timings: dict = field(default_factory=dict)
    scheduler: str | None = None
    workers: int | None = None

    def say(self, line):
        """Hand a progress line on (nothing when progress is off)."""
        _say(self.progress, line)


def _start(scenario, out, progress, warn):
    """Checks before any work, then the lock and the temporary folder: ``(run, lock)``."""
    storage.check_output(out)  # before any work: never replace what this package did not write
    out = Path(os.path.abspath(out))
    out.parent.mkdir(parents=True, exist_ok=True)
    tset = training_settings(scenario)
    network = MetricNetwork.for_model(scenario.model, scenario.hidden_layers, scenario.m_floor)
    key = design_key(scenario, network, tset)
    lock = storage.OutputLock(out).acquire()
    try:
        storage.remove_stale_temporaries(out, lock.acquired, warn)
        storage.check_output(out)  # again, now that no other run of ours can change it
        run_cache.check_checkpoint_owner(out)
        _check_dynamics(scenario, tset)
        tmp = storage.make_temporary(out)
    except BaseException:
        lock.release()
        raise
    return _Run(scenario, out, tmp, tset, network, key, progress, warn), lock


def _resume_state(run: _Run, ck: Path):
    """The training state of a checkpoint of this design, or None (unreadable: a warning)."""
    if not os.path.lexists(ck):
        return None
    try:
        state = run_cache.read_checkpoint(ck, run.key)
        run_cache.check_state_format(ck, state)
    except CacheError as exc:
        run.warn(f"{exc}; ignoring the checkpoint")
        return None
    if state is not None:
        run.say(f"resuming training from the checkpoint {ck}")
    return state


#: Branch and bound budgets below this many boxes run in this process: a local cluster costs
#: seconds to start (about 20 000 boxes' worth); the result is the same either way (the
#: chunks are fixed, see verify.py).
_LOCAL_BOXES = 50_000


def _in_process(scheduler, workers, boxes: int) -> bool:
    """Whether a branch and bound of at most ``boxes`` boxes runs here rather than on Dask."""
    return boxes == 0 or (scheduler is None and (boxes < _LOCAL_BOXES or workers == 0))


def _train_pair(run: _Run):
    """Train the pair (from a checkpoint if one is saved): ``(weights, training log)``."""
    from .continuous_certificate import VerifierCounterexamples
    from .engine import dask_client
    from .falsify import FalsifierCounterexamples

    if run.scenario.seeds:
        return _train_seeds(run)

    ck = run_cache.checkpoint_path(run.out)
    state = _resume_state(run, ck)

    def save_checkpoint(first, rounds=None):
        # the whole training state as a dict, or (weights, rounds) of older train()
        saved = dict(first) if isinstance(first, dict) else {
            "weights": np.asarray(first, dtype=float),
            "round": len(rounds) if rounds is not None else 0}
        with _signals_deferred():
            run_cache.write_checkpoint(ck, run.key, saved)
        _raise_if_signalled()

    tset, network, model = run.tset, run.network, run.scenario.model
    run.say(f"training the metric network ({network.n_weights} weights, "
            f"β = {tset.beta}, β_ℓ = {tset.beta_relaxed})")
    # besides the grid check: the falsifier's worst points of the current pair,
    # nominal and robust, where the grid never looks (next to the face x+ ∈ ∂X)
    falsifier = FalsifierCounterexamples.for_training(model, network, tset, run.scenario.seed)
    # and once the pair passes those, the verifier: is β proved over the continuous domain?
    local = _in_process(run.scheduler, run.workers, tset.resolved(model).verifier_boxes)
    with contextlib.nullcontext() if local else dask_client(run.scheduler, run.workers) as client:
        verifier = VerifierCounterexamples.for_training(model, network, tset, client=client,
                                                        progress=run.progress)
        result = train(model, network, tset, progress=run.progress, checkpoint=save_checkpoint,
                       counterexamples=falsifier, verifier=verifier, **_train_kwargs(state))
    _raise_if_signalled()
    weights = np.asarray(result.weights, dtype=float)
    if not np.all(np.isfinite(weights)):
        raise SolverError("training produced non-finite weights; nothing written")
    return weights, dict(result.log(), falsifier=falsifier.log,
                         verifier=[] if verifier is None else verifier.log,
                         resumed_from_checkpoint=state is not None, reused=False)


def _train_seeds(run: _Run):
    """Train every candidate seed (Dask tasks) and keep the falsifier's best pair.

    No checkpoint: an interrupted run trains all its seeds again. Each task asks
    its verifier in its own process (a task does not start a cluster).
    """
    from .engine import dask_client
    from .seeds import choose, proved_in_training, train_candidate

    seeds, s = run.scenario.seeds, run.scenario
    local = run.scheduler is None and run.workers == 0
    run.say(f"training {len(seeds)} candidate pairs (seeds {seeds}) "
            f"{'in this process' if local else 'on Dask'}; the falsifier's best is kept")
    args = (str(s.model_path), run.network, run.tset)
    with contextlib.nullcontext() if local else dask_client(run.scheduler, run.workers) as client:
        if client is None:
            found = []
            for seed in seeds:
                found.append(train_candidate(*args, seed))
                _raise_if_signalled()
        else:
            futures = client.map(train_candidate, *[[a] * len(seeds) for a in args], seeds,
                                 pure=False)
            found = _gather(client, futures)
    for c in found:
        run.say(f"  seed {c['seed']}: {len(c['log']['rounds'])} rounds in "
                f"{c['log']['seconds']:.0f} s, worst rate found {c['falsified_nominal']:.4f} "
                f"(robust {c['falsified_robust']:.4f})")
    best = choose(found)
    weights = np.asarray(best["weights"], dtype=float)
    if not np.all(np.isfinite(weights)):
        raise SolverError("training produced non-finite weights for every seed; nothing written")
    run.say(f"  kept seed {best['seed']}")
    table = [{k: c[k] for k in ("seed", "falsified_nominal", "falsified_robust", "seconds")}
             | {"converged": c["log"]["converged"], "rounds": len(c["log"]["rounds"]),
                "proved": proved_in_training(c)}
             for c in found]
    return weights, dict(best["log"], seed=best["seed"], candidates=table,
                         resumed_from_checkpoint=False, reused=False)


def _gather(client, futures) -> list:
    """Results of ``futures`` in order, honouring Ctrl-C and SIGTERM while waiting."""
    from distributed import wait

    try:
        while True:
            _raise_if_signalled()
            try:
                wait(futures, timeout=1.0)
            except TimeoutError:
                continue
            return client.gather(futures)
    except BaseException:
        client.cancel(futures)
        raise


def _pair_stage(run: _Run, retrain: bool, shipped) -> tuple:
    """The saved pair of this design or a new one, written to the temporary folder.

    Returns ``(source folder or None, weights, training log, metric function)``.
    """
    t0 = time.perf_counter()
    source, weights, training_log = ((None, None, None) if retrain else run_cache.find_pair(
        run.out, run.key, run.network, run.warn, shipped=shipped))
    if weights is not None:
        run.say(f"reusing the trained metric saved in {source} (key {run.key[:12]}…)")
        training_log["reused"] = True
    else:
        weights, training_log = _train_pair(run)
    run.timings["training_s"] = time.perf_counter() - t0
    network, key, tmp = run.network, run.key, run.tmp
    metric = network.casadi_function(weights)
    metric.save(str(tmp / "metric.casadi"))
    storage.write_npz(tmp / "weights.npz", weights=weights, key=np.array(key),
                      weights_sha256=np.array(storage.weights_digest(weights, key)),
                      sizes=np.array(network.sizes), m_floor=np.array(network.m_floor),
                      **plant_arrays(run.scenario.model))
    storage.write_json(tmp / "training_log.json", training_log)
    return source, weights, training_log, metric


def _certificate_stage(run: _Run, batch) -> dict:
    """Sampled certificate on the held-out grid, at the true parameter, and the robust rate."""
    scenario, model = run.scenario, run.scenario.model
    t0 = time.perf_counter()
    factor = int(scenario.training.get("certify_factor", 3))
    sizes = run.tset.resolved(model)     # sizes left at None derive from the plant
    counts, robust_counts = heldout_counts(model, sizes, factor)
    run.say(f"certifying on a held-out grid ({counts['x']}^{model.n} states × "
            f"{counts['u']}^{model.m} inputs × {counts['r']}^{model.l} parameters)")
    cert = certify(batch, model, scenario.beta, counts["x"], counts["u"], counts["r"])
    cert_true = certify(batch, model, scenario.beta, counts["x"], counts["u"], None,
                        parameters=[scenario.true_parameter])
    run.timings["certificate_s"] = time.perf_counter() - t0
    run.say(f"  β = {scenario.beta}: {cert.held}/{cert.points} held-out points hold "
            f"({100 * cert.fraction:.3f}%), worst sampled rate {cert.worst_rate:.4f}")
    t0 = time.perf_counter()
    robust = robust_rate(batch, model, robust_counts["x"], robust_counts["u"],
                         robust_counts["r"])
    run.timings["robust_s"] = time.perf_counter() - t0
    run.say(f"  robust rate β_ℓ over {robust_counts['r']}^{model.l}×"
            f"{robust_counts['r']}^{model.l} (r̂, r) pairs: {robust.beta_robust:.4f}")
    return {"cert": cert, "cert_true": cert_true, "robust": robust, "counts": counts,
            "robust_counts": robust_counts}


def _verify_and_save(run: _Run, pair: dict, grid: dict, common, options: dict):
    """The verification stage (or None without ``options["verify"]``), saved with the report."""
    t0 = time.perf_counter()
    verification = None
    if options["verify"]:
        folders = [pair["source"], run.out, *pair["shipped"]]
        verification = _verification_stage(
            run.scenario, pair["metric"], run.network, pair["weights"], grid["cert"],
            grid["robust"], common, options["scheduler"], options["workers"], run.progress,
            saved=run_cache.saved_verifications(folders, run.warn))
        storage.write_json(run.tmp / "verification.json",
                           {"format": run_cache.VERIFICATION_FORMAT,
                            "entries": run_cache.sealed(verification["entries"])})
    run.timings["verification_s"] = time.perf_counter() - t0
    return verification


def _closed_loop_stage(run: _Run, metric, common) -> dict:
    """The closed loops (learned metric with and without the estimator, common metric)."""
    scenario, model = run.scenario, run.scenario.model
    t0 = time.perf_counter()
    # the compiled online solvers (each falls back to IPOPT where it fails; see geodesic.py,
    # mhe.py and reference.py), so the report times the step a user would run
    geo = GeodesicSettings(solver=ONLINE_SOLVER)
    reference = ReferenceGenerator(model, weights=scenario.reference_weights,
                                   settings=ReferenceSettings(solver=ONLINE_SOLVER))
    mhe = replace(estimator_settings(scenario), solver=ONLINE_SOLVER)
    controller = GeodesicController(model, metric, geo)
    run.say("closed loop: learned metric, estimator on")
    loop = simulate_scenario(scenario, controller, estimator_on=True, reference=reference,
                             mhe_settings=mhe)
    run.say("closed loop: learned metric, estimator off")
    loop_off = simulate_scenario(scenario, controller, estimator_on=False, reference=reference,
                                 mhe_settings=mhe)
    loop_common = None
    if common is not None and common["result"].feasible:
        run.say("closed loop: common metric, estimator on")
        common_ctrl = GeodesicController(model, common["result"].casadi_function(), geo)
        loop_common = simulate_scenario(scenario, common_ctrl, estimator_on=True,
                                        reference=reference, mhe_settings=mhe)
    true_ref = ReferenceGenerator(model, weights=scenario.reference_weights).solve(
        scenario.setpoints[-1].x, scenario.true_parameter)
    run.timings["closed_loop_s"] = time.perf_counter() - t0
    noise_study = None
    if scenario.noise_realisations and loop.estimator_on:
        t0 = time.perf_counter()
        noise_study = _noise_stage(scenario, controller, reference, loop, run.progress)
        run.timings["noise_realisations_s"] = time.perf_counter() - t0
    return {"loop": loop, "loop_off": loop_off, "loop_common": loop_common,
            "true_ref": true_ref, "noise_study": noise_study, "geo": geo}


def _install(run: _Run) -> None:
    """Mark the temporary folder as a report, move it into place, drop the checkpoint."""
    _raise_if_signalled()
    with _signals_deferred():
        storage.write_report_marker(run.tmp, __version__)
        storage.install_report(run.tmp, run.out, run.warn)
        ck = run_cache.checkpoint_path(run.out)
        if os.path.lexists(ck):
            ck.unlink()


def run_scenario(scenario: Scenario, out: Path, retrain: bool = False, export_c: bool = True,
                 benchmark: bool = True, common_metric: bool = True, progress=print,
                 command: str = "", warn=None, verify: bool = True, scheduler: str | None = None,
                 workers: int | None = None) -> dict:
    """Run every stage of a scenario and write its report folder.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    out : Path
        Output folder (replaced atomically at the end).
    retrain : bool
        Train even if a pair for this design is saved in ``out``.
    export_c : bool
        Export and compile the C controller.
    benchmark : bool
        Time the C and Python controllers (needs ``export_c``).
    common_metric : bool
        Compute the common-metric baseline and run the loop with it.
    progress : callable or None
        Receives progress lines.
    command : str
        The command line, recorded in the report.
    warn : callable, optional
        Receives a warning line (an unreadable cached file that is skipped);
        default: printed to stderr.
    verify : bool
        Verify the rates over the continuous domain (:mod:`ccm_casadi.verify`);
        without it the report has sampled figures only and no certified rate.
    scheduler : str, optional
        Address of a Dask scheduler for the verification (default: a local cluster).
    workers : int, optional
        Workers of the local cluster (default: the machine's cores; 0: this process).

    Returns
    -------
    dict
        The summary written to ``summary.json``.

    Raises
    ------
    OutputError
        Before any work, if ``out`` must not be replaced (it holds files this
        package did not write, it is the working directory, a file, a
        symbolic link or read-only) or another run is writing it.
    ModelError
        If ``f``, ``g``, ``A`` or ``B`` is not finite at a point of a grid.
    CacheError
        If ``out`` holds a readable pair of another design (``retrain`` replaces it).
    """
    from . import report as rep

    run, lock = _start(scenario, out, progress, _warn if warn is None else warn)
    run.scheduler, run.workers = scheduler, workers
    try:
        shipped = shipped_reports(scenario.path)
        source, weights, training_log, metric = _pair_stage(run, retrain, shipped)
        pair = {"source": source, "weights": weights, "metric": metric, "shipped": shipped}
        batch = run.network.batch(weights)
        grid = _certificate_stage(run, batch)
        t0 = time.perf_counter()
        common = _common_metric_stage(scenario, grid["counts"], progress) if common_metric else None
        run.timings["common_metric_s"] = time.perf_counter() - t0
        verification = _verify_and_save(run, pair, grid, common, {
            "verify": verify, "scheduler": scheduler, "workers": workers})
        beta_certified, beta_run = _certified_rates(scenario, verification)
        loops = _closed_loop_stage(run, metric, common)
        c_export = None
        if export_c:
            t0 = time.perf_counter()
            c_export = _export_stage(scenario, metric, loops["geo"], loops["loop"], run.tmp,
                                     benchmark, progress)
            run.timings["c_export_s"] = time.perf_counter() - t0
        summary = rep.write_report(
            run.tmp, scenario=scenario, cert=grid["cert"], cert_true=grid["cert_true"],
            robust=grid["robust"], beta_certified=beta_certified, beta_run=beta_run,
            training_log=training_log, network=run.network, loop=loops["loop"],
            loop_off=loops["loop_off"], loop_common=loops["loop_common"], common=common,
            true_ref=loops["true_ref"], c_export=c_export, timings=run.timings,
            command=command, batch=batch, counts=grid["counts"],
            robust_counts=grid["robust_counts"], noise_study=loops["noise_study"],
            verification=verification)
        _install(run)
        return summary
    except BaseException:
        with _signals_deferred():
            shutil.rmtree(run.tmp, ignore_errors=True)
        raise
    finally:
        lock.release()


def _noise_stage(scenario, controller, reference, loop, progress):
    """The estimate over further noise realisations, its Cramér–Rao bound, full information."""
    from .mhe import MovingHorizonEstimator, cramer_rao_bound

    s = scenario
    settings = replace(estimator_settings(s), solver=ONLINE_SOLVER)
    estimator = MovingHorizonEstimator(s.model, s.horizon, settings)
    seeds = [s.noise_seed + i for i in range(1, s.noise_realisations + 1)]
    _say(progress, f"closed loop over {len(seeds)} further noise realisations (seeds "
                   f"{seeds[0]}–{seeds[-1]})")
    finals, failures = [], 0
    for seed in seeds:
        run = simulate_scenario(replace(s, noise_seed=seed), controller, estimator=estimator,
                       reference=reference)
        finals.append(run.estimate[-1])
        failures += int(run.estimator_failed.sum())
    # the last estimate uses y_0 … y_(K−1) and u_0 … u_(K−2)
    K = loop.u.shape[0]
    bound = cramer_rao_bound(s.model, loop.x[0], loop.u[:K - 1], s.true_parameter, s.noise_std)
    full = MovingHorizonEstimator(s.model, K - 1, replace(settings, arrival_cost=False))
    full_result = full.update(loop.y[:K], loop.u[:K - 1], s.initial_estimate)
    return {"seeds": seeds, "final_estimates": np.array(finals), "estimator_failures": failures,
            "cramer_rao_covariance": bound,
            "full_information_estimate": full_result.estimate,
            "full_information_success": full_result.success}


def _certified_rates(scenario, verification) -> tuple:
    """The verified rate (rounded down) and the rate the run uses for its envelopes.

    Without a verification there is no certified rate (NaN), and the envelopes
    use none (0): a sampled grid figure is never called certified.
    """
    if verification is None:
        return float("nan"), 0.0
    vb = verification["pair"]["verified_beta"]
    # the nearest float to a decimal at most vb is itself at most vb (vb is a float);
    # ±inf and NaN come back as they are
    certified = float(lower_text(vb))
    return certified, float(min(scenario.beta, max(certified, 0.0)))


def grid_starts(cert, robust) -> tuple:
    """The falsifier's extra starts from the sampled certificates: ``(nominal, robust)``.

    The held-out grid's 16 lowest points, failing or not (a pair whose grid all
    holds still has its grid worst next to the minimum, often at a corner of the
    box), and the robust grid's worst point.

    Parameters
    ----------
    cert : Certificate
        The held-out grid certificate (:func:`ccm_casadi.certificate.certify`).
    robust : RobustRate
        The robust grid rate (:func:`ccm_casadi.certificate.robust_rate`).

    Returns
    -------
    tuple
        Rows ``(x, u, r)`` (or ``None``) and one row ``(x, u, r, r̂)`` (or ``None``).
    """
    nominal = (cert.points_xur[np.argsort(cert.rates, kind="stable")[:16]]
               if cert.rates is not None and cert.rates.size else None)
    rw = robust.worst_point
    return nominal, (np.concatenate([rw["x"], rw["u"], rw["r"], rw["r_hat"]])[None]
                     if rw else None)


def _verification_stage(scenario, metric, network, weights, cert, robust, common, scheduler,
                        workers, progress, saved=None):
    """Verified and falsified rates of the pair and of the common metrics (one Dask cluster).

    A result saved for the same metric, plant and budgets (``saved``: key ->
    block) is reused instead of verified again; every result is returned with
    its key under ``"entries"`` so the caller can save it.
    """
    from .continuous_certificate import VerificationSettings, certify_continuous
    from .engine import dask_client

    saved = saved or {}
    settings = VerificationSettings(seed=scenario.seed, **scenario.verification)
    model = scenario.model
    starts, robust_starts = grid_starts(cert, robust)
    out = {}
    local = _in_process(scheduler, workers, max(settings.max_boxes, settings.robust_max_boxes))
    where = ("this process" if local else f"the Dask scheduler at {scheduler}" if scheduler
             else "a local Dask cluster")
    _say(progress, "verified certificate over the continuous domain")
    jobs = [("pair", metric, settings, dict(network=network, weights=weights, starts=starts,
                                             robust_starts=robust_starts))]
    if common is not None:
        for name, res in (("common", common["result"]), ("affine", common.get("affine"))):
            if res is not None and res.feasible:
                # the affine-in-state metric is parameter-independent (robust = nominal) and
                # ill-conditioned (κ = 1000): a smaller budget, reported as it ends
                s = settings if name == "common" else replace(
                    settings, max_boxes=min(settings.max_boxes, 200_000))
                jobs.append((name, res.casadi_function(), s, {}))
    out["entries"] = {}
    todo = []
    for name, fn, s, kw in jobs:
        key = run_cache.verification_key(fn, model, s)
        if key in saved:
            _say(progress, f"  reusing the saved verification of the {name} metric "
                           f"(key {key[:12]}…)")
            out[name] = dict(saved[key], reused=True)
            out["entries"][key] = saved[key]
        else:
            todo.append((name, fn, s, kw, key))
    out["workers"] = None
    if todo:
        _say(progress, f"  branch and bound in {where}")
        with contextlib.nullcontext() if local else dask_client(scheduler, workers) as client:
            out["workers"] = 0 if client is None else len(client.scheduler_info()["workers"])
            for name, fn, s, kw, key in todo:
                if name != "pair":
                    _say(progress, f"  the {'constant' if name == 'common' else 'affine-in-state'}"
                                   " common metric, same verifier")
                out[name] = certify_continuous(model, fn, settings=s, client=client,
                                               progress=progress, **kw)
                out["entries"][key] = dict(out[name], workers=out["workers"])
    if out["workers"] is None:
        out["workers"] = out["pair"].get("workers")
    return out


def _common_metric_stage(scenario, counts, progress):
    """Common metric over the whole box, β_SDP(r) sweep and their certificates."""
    from .common_metric import common_metric, heldout_certificate, sdp_rate_sweep

    model = scenario.model
    settings = common_metric_settings(model)
    _say(progress, "common-metric SDP over the whole parameter box (CVXPY + Clarabel)")
    result = common_metric(model, settings, check=False)
    cert = None
    if result.feasible:
        cert = heldout_certificate(result, model, x_count=counts["x"], u_count=counts["u"],
                                   r_count=counts["r"])
    _say(progress, f"  β_common = {result.beta:.4f}" + (
        f", held-out {cert.held}/{cert.points}, worst {cert.worst_rate:.4f}" if cert else ""))
    sweep = sdp_rate_sweep(model, r_count=3, extra=[scenario.true_parameter], settings=settings)
    lo, hi = sweep.beta_range
    _say(progress, f"  β_SDP(r) over {len(sweep.beta)} parameter values: [{lo:.4f}, {hi:.4f}]")
    # the same SDP with W(x), Y(x) affine in the state: state-dependent, parameter-independent
    affine_settings = replace(settings, degree=1, kappa=1e3)
    affine = common_metric(model, affine_settings, check=False)
    affine_cert = None
    if affine.feasible:
        affine_cert = heldout_certificate(affine, model, x_count=counts["x"],
                                          u_count=counts["u"], r_count=counts["r"])
    _say(progress, f"  common W(x) affine in x: β = {affine.beta:.4f}" + (
        f", held-out {affine_cert.held}/{affine_cert.points}, worst "
        f"{affine_cert.worst_rate:.4f}" if affine_cert else ""))
    return {"result": result, "certificate": cert, "sweep": sweep, "affine": affine,
            "affine_certificate": affine_cert}


def _export_stage(scenario, metric, geo, loop, tmp, benchmark, progress):
    """Export the controller as C, check it against Python on the run, time it."""
    from .codegen import CController, ExportSettings, build_shared_library, export_controller
    model = scenario.model
    _say(progress, "exporting the controller as C")
    exported = export_controller(model, metric, ExportSettings(geodesic=geo), tmp / "c")
    info = {"directory": "c", "files": sorted(p.name for p in (tmp / "c").iterdir())}
    with tempfile.TemporaryDirectory(prefix="ccm_c_") as work:
        lib = build_shared_library(exported, Path(work) / "libccm.so", diagnostics=False)
        cctrl = CController(lib, model)
        diffs = []
        for k in range(loop.u.shape[0]):
            res = cctrl.control(loop.y[k], loop.x_ref[k], loop.u_ref[k], loop.estimate[k])
            diffs.append(float(np.max(np.abs(np.asarray(res.u) - loop.u[k]))))
        info["max_abs_u_difference_on_run"] = max(diffs)
    if benchmark:
        info.update(_benchmark(model, metric, progress))
    return info


def _benchmark(model, metric, progress) -> dict:
    """``benchmark`` and ``benchmark_seconds``, or ``benchmark_error`` if it failed.

    The benchmark is a measurement for the report, after every result of the
    run is in: a failure (no C compiler, a harness that does not build) is
    recorded in the report, not raised.
    """
    from .benchmark import benchmark_controller

    _say(progress, "benchmarking the C and Python controllers")
    t0 = time.perf_counter()
    try:
        bench = benchmark_controller(model, metric, points=2000, python_points=300,
                                     metric_name="metric.casadi")
    except Exception as exc:  # any failure of the measurement goes in the report
        detail = str(getattr(exc, "stderr", None) or exc).strip().splitlines()
        return {"benchmark_error": detail[-1:] or [type(exc).__name__]}
    return {"benchmark": bench, "benchmark_seconds": time.perf_counter() - t0}


def main(argv=None) -> int:
    """Entry point of ``python -m ccm_casadi.run``.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        0 on success, 2 on invalid input, a refused output folder or a refused
        cache, 130 after Ctrl-C (SIGINT), 143 after SIGTERM, 1 on other errors.
    """
    parser = argparse.ArgumentParser(
        prog="python -m ccm_casadi.run",
        description="Run a scenario end to end: train and certify the metric, run the "
                    "closed loops, compare with the common metric, export C, write the report.")
    parser.add_argument("scenario", help="a .toml path, or a name NAME: problems/NAME.toml in "
                                         "the working directory, else the bundled scenario "
                                         f"({', '.join(bundled_scenarios())})")
    parser.add_argument("--out", default=None,
                        help="output folder (default: reports/NAME/ in the working directory)")
    parser.add_argument("--retrain", action="store_true",
                        help="train even if the output folder holds a pair for this design")
    parser.add_argument("--no-c", action="store_true", help="skip the C export and benchmark")
    parser.add_argument("--no-benchmark", action="store_true",
                        help="export C but skip the timing benchmark")
    parser.add_argument("--no-common", action="store_true",
                        help="skip the common-metric baseline")
    parser.add_argument("--no-verify", action="store_true",
                        help="skip the verified certificate (the report then has sampled "
                             "figures only and no certified rate)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="Dask scheduler for the verification (default: a local cluster)")
    parser.add_argument("--workers", type=int, default=None,
                        help="workers of the local Dask cluster (default: the machine's "
                             "cores; 0: verify in this process)")
    parser.add_argument("--quiet", action="store_true", help="print only errors")
    args = parser.parse_args(argv)
    out = None
    started = time.time()
    _SIGNALLED.clear()
    handlers, unraisable = {}, sys.unraisablehook
    if threading.current_thread() is threading.main_thread():
        handlers = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        sys.unraisablehook = _signal_in_finaliser_hook(unraisable)
    try:
        path = resolve_scenario(args.scenario)
        out = Path(args.out) if args.out else Path("reports") / path.stem
        storage.check_output(out)  # before loading the scenario (which runs its model file)
        scenario = load_scenario(path)
        t0 = time.perf_counter()
        summary = run_scenario(scenario, out, retrain=args.retrain, export_c=not args.no_c,
                               benchmark=not (args.no_c or args.no_benchmark),
                               common_metric=not args.no_common, verify=not args.no_verify,
                               scheduler=args.scheduler, workers=args.workers,
                               progress=None if args.quiet else print,
                               command="python -m ccm_casadi.run " + " ".join(
                                   argv if argv is not None else sys.argv[1:]))
    except CcmError as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:   # training's own handler records which signal it was
        return _interrupted(out, list(_SIGNALLED) or [getattr(exc, "signum", signal.SIGINT)],
                            started)
    except Exception:
        if _SIGNALLED:  # a solver turned the interrupt into its own error
            return _interrupted(out, list(_SIGNALLED), started)
        raise
    finally:
        for s, handler in handlers.items():
            signal.signal(s, handler)
        sys.unraisablehook = unraisable
        _SIGNALLED.clear()
    if not args.quiet:
        vb = (summary.get("certificate") or {}).get("verified_beta")
        proved = ("not verified" if vb is None else f"verified β ≥ {lower_text(vb)}" + (
            "" if vb > 0 else ": no contraction proved"))
        print(f"wrote {out}/ in {time.perf_counter() - t0:.0f} s ({proved}, final error "
              f"{summary['closed_loop']['final_error_to_true_setpoint']:.2e})")
    return 0


def _interrupted(out, signals, started: float = math.inf) -> int:
    """One line on stderr after SIGINT or SIGTERM; the exit status.

    A signal that arrives once the report folder is in place (its marker
    written since ``started``) says so: the folder is complete.
    """
    if threading.current_thread() is threading.main_thread():
        for s in (signal.SIGINT, signal.SIGTERM):  # a second Ctrl-C must not cut the line
            signal.signal(s, signal.SIG_IGN)
    signum = signals[0] if signals else signal.SIGINT
    what = "interrupted" if signum == signal.SIGINT else "terminated"
    if out is not None and storage.written_since(out, started):
        print(f"{what} after the report was written: {out}/ is complete", file=sys.stderr)
        return 128 + int(signum)
    line = f"{what}: nothing written" + (f" to {out}" if out is not None else "")
    if out is not None:
        ck = run_cache.checkpoint_path(Path(os.path.abspath(out)))
        if ck.is_file():
            line += f"; the training checkpoint {ck} is kept and the next run resumes from it"
    print(line, file=sys.stderr)
    return 128 + int(signum)


if __name__ == "__main__":
    sys.exit(main())
