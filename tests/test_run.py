"""End-to-end tests of the command line: refusal, output, cache, interruption."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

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
    assert saved["heldout_points"] > 0 and 0 <= saved["certified_fraction"] <= 1
    assert set(saved["faults"]) >= {"geodesic_fallback", "estimator_failed", "reference_failed"}
    # a second run with the same design reuses the saved pair
    summary2, lines2 = _run(path, out)
    assert summary2["training"]["reused"] is True
    assert any("reusing" in line for line in lines2)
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
