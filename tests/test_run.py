"""End-to-end tests of the command line: refusal, output, cache, interruption."""

import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from ccm_casadi import run as run_module
from ccm_casadi import run_cache, storage
from ccm_casadi.errors import CacheError
from ccm_casadi.run import main, run_scenario
from ccm_casadi.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent

TINY = """
model = "cstr"
[plant]
parameter = [1.25, 1.375]
[estimator]
initial_estimate = [2.50, 1.522]
start_step = 2
horizon = 10
[simulation]
steps = 25
x0 = [0.6, 0.01]
setpoints = [{{ step = 0, x = [0.936, 0.2] }}, {{ step = 6, x = [0.940, 0.3] }}]
[reference]
weights = [0.0, 1.0]
[design]
beta = {beta}
beta_relaxed = 0.05
hidden_layers = [6, 6]
seed = 3
[training]
x_count = 3
u_count = 2
r_count = 2
robust_r_count = 2
robust_x_count = 3
rounds = 2
max_iter = 40
check_points = 2000
verifier_boxes = 3000
[verification]
max_boxes = 3000
robust_max_boxes = 3000
falsifier_starts = 4
"""


def _scenario(tmp_path, beta=0.1, name="tiny"):
    shutil.copy(ROOT / "problems" / "cstr.py", tmp_path / "cstr.py")
    path = tmp_path / f"{name}.toml"
    path.write_text(TINY.format(beta=beta))
    return path


def _run(path, out, **kw):
    lines = []
    kw.setdefault("progress", lines.append)
    summary = run_scenario(load_scenario(path), out, export_c=False, benchmark=False,
                           common_metric=False, **kw)
    return summary, lines


def test_bad_scenario_exits_2_and_writes_nothing(tmp_path, capsys):
    path = _scenario(tmp_path)
    path.write_text(path.read_text().replace("horizon = 10", "horizon = 'ten'"))
    out = tmp_path / "out"
    assert main([str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "estimator.horizon" in err and str(path) in err
    assert not out.exists()
    assert list(tmp_path.glob(".out*")) == []


def test_run_writes_report_then_reuses_and_refuses_foreign_cache(tmp_path):
    path = _scenario(tmp_path)
    out = tmp_path / "out"
    summary, lines = _run(path, out)
    for name in ("report.md", "summary.json", "metric.casadi", "weights.npz",
                 "training_log.json", "states.png", "distance.png", "estimates.png",
                 "log_estimator_on.csv", "log_estimator_off.csv"):
        assert (out / name).is_file(), name
    log = np.genfromtxt(out / "log_estimator_on.csv", delimiter=",", names=True)
    assert log.shape == (25,) and np.all(np.isfinite(log["u1"]))
    np.testing.assert_allclose(log["r_hat1"][-1], summary["closed_loop"]["final_estimate"][0])
    saved = json.loads((out / "summary.json").read_text())
    assert saved["training"]["reused"] is False
    z = storage.read_npz(out / "weights.npz", {"plant_points": "f", "plant_successors": "f"})
    model = load_scenario(path).model  # the pair names its plant (pair.check_plant)
    assert model.fingerprint_mismatch(z["plant_points"], z["plant_successors"]) == ""
    assert saved["heldout_points"] > 0 and 0 <= saved["certified_fraction"] <= 1
    assert set(saved["faults"]) >= {"geodesic_fallback", "estimator_failed", "reference_failed"}
    # the certified rate is the verified one, never above a rate found at a domain point
    cert = saved["certificate"]
    assert cert["verified_beta"] <= cert["falsified_worst"]
    assert cert["verified_beta_relaxed"] <= cert["falsified_worst_relaxed"]
    assert cert["consistent"] is True and cert["boxes"] > 0
    assert saved["beta_certified"] <= cert["verified_beta"] + 1e-12
    assert saved["beta_relaxed_certified"] == cert["verified_beta_relaxed"]
    assert (out / "verification.json").is_file()
    assert "Verified certificate over the continuous domain" in (out / "report.md").read_text()
    # a second run with the same design reuses the saved pair and its verification
    summary2, lines2 = _run(path, out)
    assert summary2["training"]["reused"] is True
    assert any("reusing" in line for line in lines2)
    assert any("reusing the saved verification of the pair" in line for line in lines2)
    assert summary2["beta_certified"] == summary["beta_certified"]
    # another report folder beside it reuses the pair of the same design
    summary3, _ = _run(path, tmp_path / "sibling")
    assert summary3["training"]["reused"] is True
    assert summary3["beta_certified"] == summary["beta_certified"]
    # the same design with noise, the arrival-cost estimator and further noise realisations
    noisy = tmp_path / "tiny_noisy.toml"
    noisy.write_text(path.read_text().replace(
        "horizon = 10", 'horizon = 10\nmethod = "output_error"\narrival_cost = true')
        + "[noise]\nmeasurement_std = [0.01, 0.012]\nseed = 4\nrealisations = 2\n")
    summary4, _ = _run(noisy, tmp_path / "noisy")
    assert summary4["training"]["reused"] is True
    nb = summary4["noise"]
    assert nb["realisations"]["seeds"] == [5, 6]
    assert len(nb["realisations"]["final_estimates"]) == 2
    assert all(v > 0 for v in nb["cramer_rao"]["std_relative"])
    assert nb["full_information"]["success"]
    assert (tmp_path / "noisy" / "noise.png").is_file()
    assert "Cramér–Rao" in (tmp_path / "noisy" / "report.md").read_text()
    # a different design must not silently use it
    other = _scenario(tmp_path, beta=0.12, name="tiny")
    with pytest.raises(CacheError, match="--retrain"):
        _run(other, out)
    assert main([str(other), "--out", str(out), "--no-c", "--no-common", "--quiet"]) == 2


def test_interrupted_training_resumes_from_checkpoint(tmp_path):
    path = _scenario(tmp_path)
    out = tmp_path / "out"

    def interrupt(line):
        if line.startswith("round 1:"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _run(path, out, progress=interrupt)
    assert not out.exists()
    checkpoint = tmp_path / ".out.checkpoint.npz"
    assert checkpoint.is_file()
    summary, lines = _run(path, out)
    assert any("resuming training from the checkpoint" in line for line in lines)
    assert (out / "summary.json").is_file()
    assert not checkpoint.exists()


# ---------------------------------------------------------------- issue 11: reliability

FLAGS = ("--no-c", "--no-common", "--no-benchmark")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A folder with the tiny scenario, its model and a finished report ``out``."""
    base = tmp_path_factory.mktemp("trained")
    _run(_scenario(base), base / "out")
    return base


def _copy(trained, tmp_path, out=True):
    """The tiny scenario (and its finished report as ``out``) copied into ``tmp_path``."""
    for name in ("cstr.py", "tiny.toml"):
        shutil.copy(trained / name, tmp_path / name)
    if out:
        shutil.copytree(trained / "out", tmp_path / "out")
    return tmp_path / "tiny.toml", tmp_path / "out"


def _cli(*args, cwd, timeout=120):
    """``python -m ccm_casadi.run ARGS`` in a real subprocess."""
    return subprocess.run([sys.executable, "-m", "ccm_casadi.run", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _tree(folder):
    """Every path below ``folder`` with its content (files) — to prove nothing was removed."""
    return {p.relative_to(folder).as_posix(): (p.read_bytes() if p.is_file() else None)
            for p in folder.rglob("*")}


def _hidden(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_cli_refuses_an_out_holding_a_users_file_and_deletes_nothing(trained, tmp_path):
    path, out = _copy(trained, tmp_path)
    data = tmp_path / "data"
    data.mkdir()
    (data / "thesis.txt").write_text("three years of work")
    (out / "notes.txt").write_text("my notes beside the report")
    before = _tree(tmp_path)
    for target in ("data", ".", "out", tmp_path.parent):
        proc = _cli(path, "--out", target, *FLAGS, cwd=tmp_path)
        assert proc.returncode == 2, (target, proc.stderr)
        assert len(proc.stderr.splitlines()) == 1 and proc.stderr.startswith("error: --out")
        assert proc.stdout == ""               # refused before any work
        assert _tree(tmp_path) == before, target
    assert "thesis.txt" in _cli(path, "--out", "data", cwd=tmp_path).stderr
    # once the user has moved their file away, a plain rerun replaces the report
    (out / "notes.txt").unlink()
    proc = _cli(path, "--out", "out", *FLAGS, "--quiet", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (data / "thesis.txt").read_text() == "three years of work"
    marker = json.loads((out / storage.REPORT_MARKER).read_text())
    assert marker["kind"] == "report" and "weights.npz" in marker["files"]
    mask = os.umask(0o022)
    os.umask(mask)
    assert out.stat().st_mode & 0o777 == 0o777 & ~mask       # not 0700
    assert _hidden(tmp_path) == []


@pytest.mark.parametrize("case", ["file", "symlink", "read_only", "read_only_parent"])
def test_out_that_cannot_be_written_is_refused_first(tmp_path, capsys, case):
    path = _scenario(tmp_path)
    target = tmp_path / "target"
    if case == "file":
        target.write_text("a user's file")
    elif case == "symlink":
        (tmp_path / "real").mkdir()
        target.symlink_to(tmp_path / "real")
    elif case == "read_only":
        target.mkdir()
        target.chmod(0o555)
    else:
        (tmp_path / "ro").mkdir()
        (tmp_path / "ro").chmod(0o555)
        target = tmp_path / "ro" / "out"
    before = _tree(tmp_path)
    t0 = time.perf_counter()
    try:
        assert main([str(path), "--out", str(target), *FLAGS]) == 2
    finally:
        for p in (tmp_path / "target", tmp_path / "ro"):
            if p.is_dir() and not p.is_symlink():
                p.chmod(0o755)
    captured = capsys.readouterr()
    assert len(captured.err.splitlines()) == 1 and str(target) in captured.err
    assert captured.out == "" and time.perf_counter() - t0 < 5
    assert _tree(tmp_path) == before


def test_cli_corrupt_cached_weights_warn_once_and_training_runs(trained, tmp_path):
    path, out = _copy(trained, tmp_path)
    w = out / "weights.npz"
    w.write_bytes(w.read_bytes()[:300])        # truncated, as by a crash during np.savez
    proc = _cli(path, "--out", out, *FLAGS, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    warnings = [line for line in proc.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and str(w) in warnings[0], proc.stderr
    assert "training the metric network" in proc.stdout
    z = storage.read_npz(w, {"weights": "f", "key": "U", "weights_sha256": "U"})
    assert str(z["weights_sha256"]) == storage.weights_digest(z["weights"], str(z["key"]))
    # a plain rerun reuses the pair written again
    summary, lines = _run(path, out)
    assert summary["training"]["reused"] is True
    assert _hidden(tmp_path) == []


def _pair_args(trained):
    scenario = load_scenario(trained / "tiny.toml")
    tset = run_module.training_settings(scenario)
    network = run_module.MetricNetwork.for_model(scenario.model, scenario.hidden_layers)
    return run_module.design_key(scenario, network, tset), network


def _npz(path, **arrays):
    np.savez(path, **arrays)


@pytest.mark.parametrize("corrupt", [
    "weights_empty", "weights_truncated", "weights_garbage", "weights_no_key",
    "weights_no_weights", "weights_object", "weights_nan", "weights_edited",
    "weights_wrong_length", "log_truncated", "log_empty_dict", "log_list", "log_missing",
    "log_bad_round"])
def test_unreadable_cached_pair_is_skipped_with_one_warning(trained, tmp_path, corrupt):
    _, out = _copy(trained, tmp_path)
    key, network = _pair_args(trained)
    w, log = out / "weights.npz", out / "training_log.json"
    good = dict(np.load(w))
    what, how = corrupt.split("_", 1)
    if corrupt == "weights_empty":
        w.write_bytes(b"")
    elif corrupt == "weights_truncated":
        w.write_bytes(w.read_bytes()[:-100])
    elif corrupt == "weights_garbage":
        w.write_bytes(os.urandom(2000))
    elif corrupt == "weights_no_key":
        _npz(w, weights=good["weights"])
    elif corrupt == "weights_no_weights":
        _npz(w, key=good["key"])
    elif corrupt == "weights_object":
        _npz(w, weights=np.array([None] * good["weights"].size, dtype=object), key=good["key"])
    elif corrupt == "weights_nan":
        bad = good["weights"].copy()
        bad[0] = np.nan
        _npz(w, **{**good, "weights": bad})
    elif corrupt == "weights_edited":       # changed under a matching key: the hash catches it
        _npz(w, **{**good, "weights": good["weights"] * 1.001})
    elif corrupt == "weights_wrong_length":
        _npz(w, **{**good, "weights": good["weights"][:-1]})
    elif corrupt == "log_truncated":
        log.write_text(log.read_text()[:40])
    elif corrupt == "log_empty_dict":
        log.write_text("{}")
    elif corrupt == "log_list":
        log.write_text("[]")
    elif corrupt == "log_missing":
        log.unlink()
    elif corrupt == "log_bad_round":
        data = json.loads(log.read_text())
        data["rounds"][0] = {"round": 1}
        log.write_text(json.dumps(data))
    warnings = []
    assert run_cache.find_pair(out, key, network, warnings.append) == (None, None, None)
    assert len(warnings) == 1 and str(w if what == "weights" else log) in warnings[0]
    assert "\n" not in warnings[0]
    if corrupt == "weights_wrong_length":   # names the two different things, not two keys
        assert f"{network.n_weights - 1} weights" in warnings[0]
        assert f"has {network.n_weights}" in warnings[0] and "≠" not in warnings[0]


def test_only_finished_sibling_report_folders_are_cache_sources(trained, tmp_path):
    _copy(trained, tmp_path, out=False)
    key, network = _pair_args(trained)
    shutil.copytree(trained / "out", tmp_path / ".new.tmp-killed")   # a killed run's temp
    shutil.copytree(trained / "out", tmp_path / "a_broken")
    (tmp_path / "a_broken" / "weights.npz").write_bytes(b"PK\x03\x04 junk")
    shutil.copytree(trained / "out", tmp_path / "unfinished")           # no marker, no summary
    (tmp_path / "unfinished" / storage.REPORT_MARKER).unlink()
    (tmp_path / "unfinished" / "summary.json").unlink()
    warnings = []
    assert run_cache.find_pair(tmp_path / "new", key, network, warnings.append)[0] is None
    assert len(warnings) == 1 and "a_broken" in warnings[0]
    shutil.copytree(trained / "out", tmp_path / "b_good")
    legacy = tmp_path / "c_legacy"                                       # written before the marker
    shutil.copytree(trained / "out", legacy)
    (legacy / storage.REPORT_MARKER).unlink()
    warnings = []
    folder, weights, log = run_cache.find_pair(tmp_path / "new", key, network, warnings.append)
    assert folder == tmp_path / "b_good" and len(warnings) == 1 and log["rounds"]
    shutil.rmtree(tmp_path / "b_good")
    assert run_cache.find_pair(tmp_path / "new", key, network, lambda line: None)[0] == legacy


def test_stale_temporaries_are_removed_and_never_reused(trained, tmp_path):
    path, out = _copy(trained, tmp_path, out=False)
    stale = tmp_path / ".out.tmp-killed"                 # a SIGKILLed run's temp: full pair
    shutil.copytree(trained / "out", stale)
    storage.write_json(stale / storage.REPORT_MARKER,
                       {"package": "ccm_casadi", "schema": 1, "kind": "temporary"})
    old = time.time() - 60
    os.utime(stale / storage.REPORT_MARKER, (old, old))
    mine = tmp_path / ".out.tmp-mine"                   # same pattern, a user's: kept
    mine.mkdir()
    (mine / "keep.txt").write_text("mine")
    warnings = []
    summary, lines = _run(path, out, warn=warnings.append)
    assert summary["training"]["reused"] is False and not any("reusing" in x for x in lines)
    assert not stale.exists() and (mine / "keep.txt").read_text() == "mine"
    assert any("removed" in x and ".out.tmp-killed" in x for x in warnings)
    assert _hidden(tmp_path) == [".out.tmp-mine"]


def test_second_run_on_the_same_out_is_refused_cleanly(trained, tmp_path, capsys):
    path, out = _copy(trained, tmp_path)
    before = _tree(tmp_path)
    with storage.OutputLock(out):                        # another run holds it
        assert main([str(path), "--out", str(out), *FLAGS]) == 2
        lock_file = storage.lock_path(out).read_text()
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "another run" in err
    assert lock_file == f"ccm_casadi output lock, process {os.getpid()}\n"
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("content", [b"PK\x03\x04" + bytes(range(64)), b"my notes\n", None],
                         ids=["torn zip", "text", "symlink"])
def test_a_file_at_the_checkpoint_path_that_is_not_a_checkpoint_is_refused(
        trained, tmp_path, capsys, content):
    """Not a readable checkpoint (torn, the user's own file, a symbolic link): it may be the
    user's, so the run stops with one line and leaves it (and everything else) as it was."""
    path, out = _copy(trained, tmp_path)
    ck = tmp_path / ".out.checkpoint.npz"
    if content is None:
        (tmp_path / "precious.txt").write_text("precious\n")
        ck.symlink_to(tmp_path / "precious.txt")
    else:
        ck.write_bytes(content)
    before = _tree(tmp_path)
    assert main([str(path), "--out", str(out), "--retrain", "--quiet", *FLAGS]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "not a training checkpoint" in err and str(ck) in err
    assert _tree(tmp_path) == before and os.path.lexists(ck)


def test_a_checkpoint_of_another_design_is_replaced(trained, tmp_path, capsys):
    path, out = _copy(trained, tmp_path)
    ck = tmp_path / ".out.checkpoint.npz"
    run_cache.write_checkpoint(ck, "another design", {"weights": np.zeros(3)})
    assert main([str(path), "--out", str(out), "--retrain", "--quiet", *FLAGS]) == 0
    assert not ck.exists()
    assert json.loads((out / "summary.json").read_text())["training"]["reused"] is False
    assert _hidden(tmp_path) == []


@pytest.mark.parametrize("installed", [True, False])
def test_ctrl_c_says_whether_the_report_was_written(trained, tmp_path, monkeypatch, capsys,
                                                     installed):
    """Found by a review: a Ctrl-C once the report was in place said "nothing written"."""
    path, out = _copy(trained, tmp_path)

    def interrupted_run(scenario, out, **kwargs):
        if installed:   # the signal came in the last moments, after the folder was moved in
            storage.write_report_marker(out, "test")
        raise KeyboardInterrupt

    monkeypatch.setattr(run_module, "run_scenario", interrupted_run)
    assert main([str(path), "--out", str(out), *FLAGS]) == 130
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert ("is complete" in err) == installed and ("nothing written" in err) != installed


def test_a_signal_inside_a_finaliser_prints_no_traceback(trained, tmp_path, monkeypatch,
                                                        capsys):
    """Found by a review: once in six Ctrl-Cs, "Exception ignored in: <function WeakSet…>"
    and a traceback came before the run's line (the signal landed in a weakref callback)."""
    path, out = _copy(trained, tmp_path)
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", seen.append)

    class Finalised:
        def __del__(self):
            run_module._on_signal(signal.SIGINT, None)   # the signal arrives here

    def interrupted_run(scenario, out, **kwargs):
        Finalised()   # collected at once: its KeyboardInterrupt cannot propagate
        run_module._raise_if_signalled()

    monkeypatch.setattr(run_module, "run_scenario", interrupted_run)
    assert main([str(path), "--out", str(out), *FLAGS]) == 130
    assert seen == [] and len(capsys.readouterr().err.strip().splitlines()) == 1
    assert sys.unraisablehook == seen.append   # restored


def test_checkpoint_holds_the_whole_training_state(trained, tmp_path, monkeypatch):
    path, _ = _copy(trained, tmp_path, out=False)
    key, network = _pair_args(trained)
    state = {"weights": np.linspace(-1, 1, network.n_weights), "round": 3,
             "points": np.arange(12.0).reshape(4, 3), "converged": False,
             "rng": {"bit_generator": "PCG64", "state": {"state": 2 ** 100 + 1, "inc": 7}},
             "rounds": [{"round": 1, "loss": 0.5}], "nothing": None}
    seen = []

    def fake_train(model, net, settings, progress=None, checkpoint=None, initial_state=None,
                   counterexamples=None, verifier=None):
        seen.append(initial_state)
        if initial_state is None:
            checkpoint(state)
            raise KeyboardInterrupt
        raise RuntimeError("stop here")

    monkeypatch.setattr(run_module, "train", fake_train)
    with pytest.raises(KeyboardInterrupt):
        _run(path, tmp_path / "out")
    ck = tmp_path / ".out.checkpoint.npz"
    saved = run_cache.read_checkpoint(ck, key)
    with pytest.raises(RuntimeError, match="stop here"):
        _run(path, tmp_path / "out")
    assert seen[0] is None
    for got in (saved, seen[1]):
        assert set(got) == set(state)
        np.testing.assert_array_equal(got["weights"], state["weights"])
        np.testing.assert_array_equal(got["points"], state["points"])
        assert got["round"] == 3 and got["converged"] is False and got["nothing"] is None
        assert got["rng"] == state["rng"] and got["rounds"] == state["rounds"]
    assert run_cache.read_checkpoint(ck, "another key") is None
    z = dict(np.load(ck))
    z["state.weights"] = z["state.weights"] + 1e-9       # edited: the hash refuses it
    np.savez(ck, **z)
    with pytest.raises(CacheError, match="SHA-256"):
        run_cache.read_checkpoint(ck, key)
    assert _hidden(tmp_path) == [".out.checkpoint.npz"]


def test_non_finite_dynamics_on_the_grid_is_an_error_before_training(tmp_path, capsys):
    path = _scenario(tmp_path)
    model = tmp_path / "cstr.py"
    model.write_text(model.read_text().replace(
        "0.9 * x[1] + 0.1 * r[1] * (1 - x[0]) * arrhenius,",
        "0.9 * x[1] + 0.1 * r[1] * (1 - x[0]) * arrhenius\n"
        "        + ca.if_else(x[0] > 1.05, float('nan'), 0),"))
    assert "nan" in model.read_text()
    assert main([str(path), "--out", str(tmp_path / "out"), *FLAGS]) == 2
    captured = capsys.readouterr()
    assert len(captured.err.splitlines()) == 1
    assert "f not finite at x = [1.1, -0.1]" in captured.err and "training grid" in captured.err
    assert "training the metric" not in captured.out and not (tmp_path / "out").exists()
    assert _hidden(tmp_path) == []


def test_inputs_outside_the_boxes_are_flagged_and_counted(trained):
    from ccm_casadi.closed_loop import simulate_scenario
    from ccm_casadi.geodesic import GeodesicController, GeodesicSettings
    scenario = load_scenario(trained / "tiny.toml")
    model = scenario.model
    metric = ca.Function.load(str(trained / "out" / "metric.casadi"))
    ctrl = GeodesicController(model, metric, GeodesicSettings())
    inside = ([0.9, 0.3], [0.936, 0.2], [0.0], [2.0, 2.0])
    assert ctrl.control(*inside).outside_box is False
    for i, value in ((0, [1e300, 0.3]), (1, [0.936, -1e300]), (3, [2.0, 1e300]),
                     (3, [1.0, 2.0])):
        args = list(inside)
        args[i] = value
        res = ctrl.control(*args)
        assert res.outside_box is True, (i, value)
        assert np.all(np.isfinite(res.u)) and model.input_box[0, 0] <= res.u[0] <= 1.0

    def excursion(k, y):
        if k == 4:
            y[1] = model.state_box[1, 1] + 0.05
        return y

    loop = simulate_scenario(scenario, ctrl, estimator_on=False, measurement=excursion)
    assert loop.faults["outside_box"] == 1 and loop.fault_steps()["outside_box"] == [4]
    assert np.all(np.isfinite(loop.u))


SLOW = {"x_count = 3": "x_count = 14", "u_count = 2": "u_count = 3", "rounds = 2": "rounds = 4",
        "max_iter = 40": "max_iter = 400",
        "check_points = 2000": "check_points = 20000\ncertify_factor = 1",
        "hidden_layers = [6, 6]": "hidden_layers = [24, 24]", "steps = 25": "steps = 12"}


#: Heavier still: one IPOPT solve lasts long enough to print its "  round 1 iter" line.
HEAVY = {**SLOW, "x_count = 3": "x_count = 20",
         "hidden_layers = [6, 6]": "hidden_layers = [32, 32]"}


def _slow_scenario(tmp_path, edits=SLOW):
    """A scenario whose training takes a few seconds per round (to be interrupted)."""
    path = _scenario(tmp_path, beta=0.2, name="slow")
    text = path.read_text()
    for old, new in edits.items():
        assert old in text, old
        text = text.replace(old, new)
    path.write_text(text)
    return path


class _Lines:
    """A subprocess's stdout lines, read by a thread, so waiting for one can time out."""

    def __init__(self, proc):
        self.q = queue.Queue()
        self.seen = []
        threading.Thread(target=self._read, args=(proc.stdout,), daemon=True).start()

    def _read(self, stream):
        for line in stream:
            self.q.put(line)
        self.q.put(None)

    def wait_for(self, prefix, timeout=60):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                line = self.q.get(timeout=max(0.01, end - time.monotonic()))
            except queue.Empty:
                break
            if line is None:
                break
            self.seen.append(line)
            if line.startswith(prefix):
                return line
        raise AssertionError(f"no line starting {prefix!r}; got {self.seen}")

    def rest(self):
        out = []
        while True:
            line = self.q.get(timeout=30)
            if line is None:
                return "".join(self.seen + out)
            out.append(line)


def _start(path, out, cwd):
    proc = subprocess.Popen([sys.executable, "-m", "ccm_casadi.run", str(path), "--out", str(out),
                             *FLAGS], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    return proc, _Lines(proc)


@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_inside_ipopt_stops_at_once_with_one_line(tmp_path, sig, status):
    """A real Ctrl-C (or SIGTERM) in the middle of IPOPT's first round."""
    path = _slow_scenario(tmp_path, HEAVY if sig == signal.SIGINT else SLOW)
    proc, lines = _start(path, "rep", tmp_path)
    try:
        lines.wait_for("training the metric network")
        if sig == signal.SIGINT:
            lines.wait_for("  round 1 iter")   # printed from IPOPT's iteration callback
        else:
            time.sleep(0.7)
        t0 = time.monotonic()
        proc.send_signal(sig)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    err = proc.stderr.read()
    assert proc.returncode == status, (lines.rest(), err)
    assert time.monotonic() - t0 < 10                    # not after the whole round budget
    assert len(err.splitlines()) == 1 and err.startswith(
        "interrupted: " if sig == signal.SIGINT else "terminated: "), err
    assert "round 1:" not in lines.rest()              # stopped inside the first round
    assert not (tmp_path / "rep").exists()
    assert [h for h in _hidden(tmp_path) if h != ".rep.checkpoint.npz"] == []   # no temp, no lock


def test_ctrl_c_after_a_round_keeps_the_checkpoint_and_a_rerun_resumes(tmp_path):
    path = _slow_scenario(tmp_path)
    proc, lines = _start(path, "rep", tmp_path)
    try:
        lines.wait_for("round 1:")
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    err = proc.stderr.read()
    assert proc.returncode == 130, err
    ck = tmp_path / ".rep.checkpoint.npz"
    assert len(err.splitlines()) == 1 and str(ck) in err and "resumes" in err
    assert not (tmp_path / "rep").exists() and _hidden(tmp_path) == [".rep.checkpoint.npz"]
    storage.read_npz(ck, {"key": "U", "weights_sha256": "U", "state.weights": "f"})
    summary, out_lines = _run(path, tmp_path / "rep")
    assert any("resuming training from the checkpoint" in x for x in out_lines)
    assert summary["training"]["reused"] is False
    assert not ck.exists() and _hidden(tmp_path) == []


def test_resumed_training_gives_the_uninterrupted_weights(tmp_path):
    """The checkpoint holds the whole training state: resuming changes nothing, bit for bit."""
    path = _scenario(tmp_path)
    _run(path, tmp_path / "ref")
    out = tmp_path / "out"

    def interrupt(line):
        if line.startswith("round 1:"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _run(path, out, progress=interrupt, retrain=True)
    summary, lines = _run(path, out, retrain=True)
    assert any("resuming training from the checkpoint" in line for line in lines)
    ref = json.loads((tmp_path / "ref" / "training_log.json").read_text())
    got = json.loads((out / "training_log.json").read_text())
    assert len(got["rounds"]) == len(ref["rounds"]) and got["points"] == ref["points"]
    np.testing.assert_array_equal(np.load(out / "weights.npz")["weights"],
                                  np.load(tmp_path / "ref" / "weights.npz")["weights"])


@pytest.mark.parametrize("name", sorted(p.parent.name for p in
                                        (ROOT / "reports").glob("[!.]*/weights.npz")))
def test_every_committed_pair_is_the_current_codes_design(name):
    # a committed report's pair was trained under the key the code computes today: a
    # change to what training produces (run.TRAINING_FORMAT, the n > 2 hinge) shows here
    scenario = load_scenario(ROOT / "problems" / f"{name}.toml")
    tset = run_module.training_settings(scenario)
    network = run_module.MetricNetwork.for_model(scenario.model, scenario.hidden_layers)
    key = str(np.load(ROOT / "reports" / name / "weights.npz")["key"])
    assert key == run_module.design_key(scenario, network, tset)


@pytest.mark.parametrize("boxes", [None, 0])
def test_design_key_carries_the_verifier_version_only_when_training_asks_it(monkeypatch, boxes):
    from dataclasses import replace
    scenario = load_scenario(ROOT / "problems" / "paper_example.toml")
    tset = replace(run_module.training_settings(scenario), verifier_boxes=boxes)
    network = run_module.MetricNetwork.for_model(scenario.model, scenario.hidden_layers)
    before = run_module.design_key(scenario, network, tset)
    monkeypatch.setattr(run_module, "VERIFIER_VERSION", run_module.VERIFIER_VERSION + 1)
    after = run_module.design_key(scenario, network, tset)
    assert (before != after) == (boxes is None)     # None: the default 1 M boxes per call
