"""Command line: run a scenario end to end and write its report.

``python -m ccm_casadi.run NAME`` runs ``problems/NAME.toml``;
``python -m ccm_casadi.run path/to/file.toml`` runs any scenario file. The
stages are: load and validate the scenario; train the parameter-dependent
metric (or reuse the saved one); certify it on a held-out grid; compute the
robust rate of Proposition 1; compute the common-metric baseline; run the
closed loops (estimator on, estimator off, common metric); export the
controller as C; write ``report.md``, the figures and ``summary.json``.

Everything is written into a temporary folder beside the output folder and
moved into place at the end, so an interrupted or failed run leaves no partial
output. Errors in the input give one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from .certificate import certify, heldout_axis, robust_rate
from .closed_loop import estimator_settings, simulate
from .errors import CacheError, CcmError
from .geodesic import GeodesicController, GeodesicSettings
from .network import MetricNetwork
from .reference import ReferenceGenerator
from .scenario import Scenario, load_scenario, resolve_scenario  # noqa: F401 (old import path)
from .training import TrainingSettings, train

__all__ = ["main", "resolve_scenario", "design_key", "training_settings", "run_scenario"]

_ROOT = Path(__file__).resolve().parent.parent

#: Part of the cache key: bump when the training code changes what a design produces.
TRAINING_FORMAT = 2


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
        Hex SHA-256 of the model source, the boxes, the architecture and the
        training settings.
    """
    m = scenario.model
    blob = json.dumps({
        "model": m.source_hash, "boxes": [m.state_box.tolist(), m.input_box.tolist(),
                                          m.parameter_box.tolist()],
        "network": {"sizes": network.sizes, "m_floor": network.m_floor},
        # a setting left at None means "as before the setting existed": not in the key
        "training": {k: v for k, v in asdict(settings).items() if v is not None},
        "format": TRAINING_FORMAT}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def _load_cached(out: Path, key: str, network: MetricNetwork):
    """Weights saved in ``out`` for this key; None if absent; error if foreign."""
    path = out / "weights.npz"
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as z:
        saved_key = str(z["key"])
        weights = np.array(z["weights"])
    if saved_key != key or weights.shape != (network.n_weights,):
        raise CacheError(
            f"{path} holds a metric trained for another problem or design "
            f"(key {saved_key[:12]}… ≠ {key[:12]}…); rerun with --retrain to replace it")
    return weights


def _find_cached(out: Path, key: str, network: MetricNetwork):
    """Folder holding the saved pair to reuse.

    ``out`` itself or a sibling report folder whose pair has this key; failing
    both, ``out`` if it holds a pair at all (which :func:`_load_cached` then
    refuses as foreign), else ``None``.
    """
    candidates = [out / "weights.npz"] + sorted(
        p for p in out.parent.glob("*/weights.npz") if p.parent != out)
    for path in candidates:
        if not path.is_file():
            continue
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["key"]) == key:
                    return path.parent
        except (OSError, KeyError, ValueError):
            continue
    return out if (out / "weights.npz").is_file() else None


def _checkpoint_path(out: Path) -> Path:
    return out.parent / f".{out.name}.checkpoint.npz"


def _say(progress, line):
    if progress is not None:
        progress(line)


def run_scenario(scenario: Scenario, out: Path, retrain: bool = False, export_c: bool = True,
                 benchmark: bool = True, common_metric: bool = True, progress=print,
                 command: str = "") -> dict:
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

    Returns
    -------
    dict
        The summary written to ``summary.json``.
    """
    from . import report as rep

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    timings = {}
    model = scenario.model
    tset = training_settings(scenario)
    network = MetricNetwork.for_model(model, scenario.hidden_layers)
    key = design_key(scenario, network, tset)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        # ---- offline: training (or the saved pair) ----
        t0 = time.perf_counter()
        source = None if retrain else _find_cached(out, key, network)
        weights = None if source is None else _load_cached(source, key, network)
        training_log = None
        if weights is not None:
            _say(progress, f"reusing the trained metric saved in {source} (key {key[:12]}…)")
            log_path = source / "training_log.json"
            if log_path.is_file():
                training_log = json.loads(log_path.read_text())
                training_log["reused"] = True
        else:
            ck = _checkpoint_path(out)
            start = None
            if ck.is_file():
                with np.load(ck, allow_pickle=False) as z:
                    if str(z["key"]) == key:
                        start = np.array(z["weights"])
                        _say(progress, f"resuming training from the checkpoint {ck}")

            def save_checkpoint(theta, rounds, ck=ck):
                np.savez(ck, weights=theta, key=key)

            _say(progress, f"training the metric network ({network.n_weights} weights, "
                           f"β = {tset.beta}, β_ℓ = {tset.beta_relaxed})")
            result = train(model, network, tset, initial_weights=start, progress=progress,
                           checkpoint=save_checkpoint)
            weights = result.weights
            training_log = {"rounds": [asdict(r) for r in result.rounds],
                            "seconds": result.seconds, "points": result.points,
                            "dropped": result.dropped, "converged": result.converged,
                            "solver_status": result.solver_status, "settings": result.settings,
                            "resumed_from_checkpoint": start is not None, "reused": False}
        timings["training_s"] = time.perf_counter() - t0
        metric = network.casadi_function(weights)
        metric.save(str(tmp / "metric.casadi"))
        np.savez(tmp / "weights.npz", weights=weights, key=key,
                 sizes=np.array(network.sizes), m_floor=network.m_floor)
        (tmp / "training_log.json").write_text(json.dumps(training_log, indent=1))
        batch = network.batch(weights)

        # ---- certificate on a held-out grid ----
        t0 = time.perf_counter()
        factor = int(scenario.training.get("certify_factor", 3))
        counts = {"x": heldout_axis(tset.x_count, factor), "u": heldout_axis(tset.u_count, factor),
                  "r": heldout_axis(tset.r_count, factor)}
        _say(progress, f"certifying on a held-out grid ({counts['x']}^{model.n} states × "
                       f"{counts['u']}^{model.m} inputs × {counts['r']}^{model.l} parameters)")
        cert = certify(batch, model, scenario.beta, counts["x"], counts["u"], counts["r"])
        cert_true = certify(batch, model, scenario.beta, counts["x"], counts["u"], None,
                            parameters=[scenario.true_parameter])
        beta_certified = float(np.floor(cert.worst_rate * 1e4) / 1e4)
        beta_run = min(scenario.beta, beta_certified) if beta_certified > 0 else scenario.beta
        timings["certificate_s"] = time.perf_counter() - t0
        _say(progress, f"  β = {scenario.beta}: {cert.held}/{cert.points} held-out points hold "
                       f"({100 * cert.fraction:.3f}%), worst rate {cert.worst_rate:.4f}")
        t0 = time.perf_counter()
        robust_counts = {"x": heldout_axis(tset.x_count, factor), "u": counts["u"],
                         "r": max(3, tset.robust_r_count + 2)}
        robust = robust_rate(batch, model, robust_counts["x"], robust_counts["u"],
                             robust_counts["r"])
        timings["robust_s"] = time.perf_counter() - t0
        _say(progress, f"  robust rate β_ℓ over {robust_counts['r']}^{model.l}×"
                       f"{robust_counts['r']}^{model.l} (r̂, r) pairs: {robust.beta_robust:.4f}")

        # ---- common-metric baseline ----
        t0 = time.perf_counter()
        common = _common_metric_stage(scenario, counts, progress) if common_metric else None
        timings["common_metric_s"] = time.perf_counter() - t0

        # ---- closed loops ----
        t0 = time.perf_counter()
        geo = GeodesicSettings()
        reference = ReferenceGenerator(model, weights=scenario.reference_weights)
        controller = GeodesicController(model, metric, geo)
        _say(progress, "closed loop: learned metric, estimator on")
        loop = simulate(scenario, controller, estimator_on=True, reference=reference)
        _say(progress, "closed loop: learned metric, estimator off")
        loop_off = simulate(scenario, controller, estimator_on=False, reference=reference)
        loop_common = None
        if common is not None and common["result"].feasible:
            _say(progress, "closed loop: common metric, estimator on")
            common_ctrl = GeodesicController(model, common["result"].casadi_function(), geo)
            loop_common = simulate(scenario, common_ctrl, estimator_on=True,
                                   reference=reference)
        true_ref = ReferenceGenerator(model, weights=scenario.reference_weights).solve(
            scenario.setpoints[-1].x, scenario.true_parameter)
        timings["closed_loop_s"] = time.perf_counter() - t0
        noise_study = None
        if scenario.noise_realisations and loop.estimator_on:
            t0 = time.perf_counter()
            noise_study = _noise_stage(scenario, controller, reference, loop, progress)
            timings["noise_realisations_s"] = time.perf_counter() - t0

        # ---- C export ----
        c_export = None
        if export_c:
            t0 = time.perf_counter()
            c_export = _export_stage(scenario, metric, geo, loop, tmp, benchmark, progress)
            timings["c_export_s"] = time.perf_counter() - t0

        summary = rep.write_report(
            tmp, scenario=scenario, cert=cert, cert_true=cert_true, robust=robust,
            beta_certified=beta_certified, beta_run=beta_run, training_log=training_log,
            network=network, loop=loop, loop_off=loop_off, loop_common=loop_common,
            common=common, true_ref=true_ref, c_export=c_export, timings=timings,
            command=command, batch=batch, counts=counts, robust_counts=robust_counts,
            noise_study=noise_study)
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
        ck = _checkpoint_path(out)
        if ck.exists():
            ck.unlink()
        return summary
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _noise_stage(scenario, controller, reference, loop, progress):
    """The estimate over further noise realisations, its Cramér–Rao bound, full information."""
    from .mhe import MovingHorizonEstimator, cramer_rao_bound

    s = scenario
    settings = estimator_settings(s)
    estimator = MovingHorizonEstimator(s.model, s.horizon, settings)
    seeds = [s.noise_seed + i for i in range(1, s.noise_realisations + 1)]
    _say(progress, f"closed loop over {len(seeds)} further noise realisations (seeds "
                   f"{seeds[0]}–{seeds[-1]})")
    finals, failures = [], 0
    for seed in seeds:
        run = simulate(replace(s, noise_seed=seed), controller, estimator=estimator,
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


def _common_metric_stage(scenario, counts, progress):
    """Common metric over the whole box, β_SDP(r) sweep and their certificates."""
    from .common_metric import (
        CommonMetricSettings,
        common_metric,
        heldout_certificate,
        sdp_rate_sweep,
    )
    model = scenario.model
    settings = CommonMetricSettings()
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
    from .export_c import CController, ExportSettings, build_shared_library, export_controller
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
        import subprocess
        bench = _ROOT / "benchmarks" / "bench_controller.py"
        if bench.is_file():
            _say(progress, "benchmarking the C and Python controllers")
            js = tmp / "benchmark.json"
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, str(bench), str(js), "--metric",
                                   str(tmp / "metric.casadi"), "--model",
                                   str(scenario.model_path), "--points", "2000",
                                   "--python-points", "300"], capture_output=True, text=True)
            if proc.returncode == 0 and js.is_file():
                info["benchmark"] = json.loads(js.read_text())
                info["benchmark_seconds"] = time.perf_counter() - t0
                js.unlink()
            else:
                info["benchmark_error"] = proc.stderr.strip().splitlines()[-1:] or ["failed"]
    return info


def main(argv=None) -> int:
    """Entry point of ``python -m ccm_casadi.run``.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        0 on success, 2 on invalid input or a refused cache, 1 on other errors.
    """
    parser = argparse.ArgumentParser(
        prog="python -m ccm_casadi.run",
        description="Run a scenario end to end: train and certify the metric, run the "
                    "closed loops, compare with the common metric, export C, write the report.")
    parser.add_argument("scenario", help="a scenario name (problems/NAME.toml) or a .toml path")
    parser.add_argument("--out", default=None,
                        help="output folder (default: reports/NAME/)")
    parser.add_argument("--retrain", action="store_true",
                        help="train even if the output folder holds a pair for this design")
    parser.add_argument("--no-c", action="store_true", help="skip the C export and benchmark")
    parser.add_argument("--no-benchmark", action="store_true",
                        help="export C but skip the timing benchmark")
    parser.add_argument("--no-common", action="store_true",
                        help="skip the common-metric baseline")
    parser.add_argument("--quiet", action="store_true", help="print only errors")
    args = parser.parse_args(argv)
    try:
        path = resolve_scenario(args.scenario)
        scenario = load_scenario(path)
        out = Path(args.out) if args.out else Path("reports") / scenario.name
        t0 = time.perf_counter()
        summary = run_scenario(scenario, out, retrain=args.retrain, export_c=not args.no_c,
                               benchmark=not (args.no_c or args.no_benchmark),
                               common_metric=not args.no_common,
                               progress=None if args.quiet else print,
                               command="python -m ccm_casadi.run " + " ".join(
                                   argv if argv is not None else sys.argv[1:]))
    except CcmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: nothing written; a training checkpoint is kept for the next run",
              file=sys.stderr)
        return 130
    if not args.quiet:
        print(f"wrote {out}/ in {time.perf_counter() - t0:.0f} s "
              f"(β certified {summary['beta_certified']}, final error "
              f"{summary['closed_loop']['final_error_to_true_setpoint']:.2e})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
