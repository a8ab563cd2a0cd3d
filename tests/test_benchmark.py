"""The controller benchmark as a package function (``ccm_casadi.benchmark``)."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from ccm_casadi import run as run_module
from ccm_casadi.benchmark import benchmark_controller, sample_points
from ccm_casadi.model import load_model
from ccm_casadi.scenario import bundled_problems

ROOT = Path(__file__).resolve().parent.parent
needs_cc = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")


def test_sample_points_lie_in_the_boxes_or_near_the_reference():
    model = load_model(bundled_problems() / "cstr.py")
    p = sample_points(model, 50, seed=1)
    n, m = model.n, model.m
    assert p.shape == (50, 2 * n + m + model.l)
    assert (p[:, :n] >= model.state_box[:, 0]).all() and (p[:, :n] <= model.state_box[:, 1]).all()
    near = sample_points(model, 50, seed=1, near=0.01)
    assert abs(near[:, :n] - near[:, n:2 * n]).max() <= 0.01


@needs_cc
def test_benchmark_is_a_function_and_the_cli_is_thin(tmp_path):
    model = load_model(bundled_problems() / "cstr.py")
    summary = benchmark_controller(model, points=12, python_points=4, rounds=1)
    for key in ("c_step_us_median", "ctypes_step_us_median", "python_step_ms_median",
                "speedup", "max_abs_u_difference_c_vs_python"):
        assert summary[key] >= 0, key
    assert summary["points"] == 12 and summary["python_points"] == 4
    assert summary["c_nonzero_return_codes"] == 0
    assert summary["max_abs_u_difference_c_vs_python"] < 1e-6
    assert summary["metric"].startswith("random tanh MLP")
    json.dumps(summary)                       # JSON-ready
    out = tmp_path / "b.json"
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_controller.py"),
                           str(out), "--points", "8", "--python-points", "2", "--rounds", "1"],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(out.read_text())["points"] == 8 and "wrote" in proc.stdout


def test_a_failing_benchmark_is_recorded_not_raised(monkeypatch):
    def broken(*args, **kwargs):
        raise subprocess.CalledProcessError(1, ["cc"], stderr="cc: error: no input\nlast line")
    monkeypatch.setattr("ccm_casadi.benchmark.benchmark_controller", broken)
    lines = []
    info = run_module._benchmark(None, None, lines.append)
    assert info == {"benchmark_error": ["last line"]}
    assert lines == ["benchmarking the C and Python controllers"]
