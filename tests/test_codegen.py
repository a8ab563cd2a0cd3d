"""Tests of the code-generated C controller (ccm_casadi.codegen, issues 5, 11 and 12).

The C code is compiled with the system ``cc``; without a C compiler the tests
that compile are skipped. The library most tests use is compiled once per
module (fixture ``c_controller``).
"""

import ast
import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import ccm_casadi.codegen
from ccm_casadi.closed_loop import simulate_scenario
from ccm_casadi.codegen import (
    OUTSIDE_BOX_FLAG,
    RETURN_CODES,
    CClosedLoopController,
    CController,
    ExportSettings,
    build_shared_library,
    export_controller,
    generate_sources,
    main,
)
from ccm_casadi.errors import BuildError, CacheError, CcmError
from ccm_casadi.geodesic import GeodesicController, GeodesicSettings, random_mlp_metric
from ccm_casadi.mhe import MheSettings, MovingHorizonEstimator
from ccm_casadi.model import Model, load_model
from ccm_casadi.reference import ReferenceGenerator
from ccm_casadi.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "problems" / "paper_example.toml"
FIXTURES = Path(__file__).resolve().parent / "fixtures" / "codegen_reference"
CC = shutil.which("cc")
needs_cc = pytest.mark.skipif(CC is None, reason="no C compiler `cc` on PATH")

R_TRUE = np.array([1.25, 1.375])  # the paper's true Damköhler numbers
# minus the LQR gain of the CSTR at the reference below: makes the random
# network's K stabilising, so that the closed-loop test follows a converging
# trajectory (a diverging one would amplify rounding differences)
K_OFFSET = np.array([[0.1306, -0.5425]])


@pytest.fixture(scope="module")
def cstr():
    return load_model(ROOT / "problems" / "cstr.py")


@pytest.fixture(scope="module")
def metric():
    # the trained network's shape: 3 tanh layers of 15, M = 0.1 I + L L'
    return random_mlp_metric(2, 1, 2, seed=1, k_offset=K_OFFSET)


@pytest.fixture(scope="module")
def exported(cstr, metric, tmp_path_factory):
    out = tmp_path_factory.mktemp("c_controller")
    return export_controller(cstr, metric, ExportSettings(), out)


@pytest.fixture(scope="module")
def c_controller(cstr, exported):
    if CC is None:
        pytest.skip("no C compiler `cc` on PATH")
    lib = build_shared_library(exported, cflags=("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror",
                                                 "-pedantic"))
    return CController(lib, cstr, n_interior=cstr.n * (GeodesicSettings().degree - 1))


@pytest.fixture(scope="module")
def python_controller(cstr, metric):
    return GeodesicController(cstr, metric, GeodesicSettings())


def reference_point(model):
    """Steady state of the CSTR at x2 = 0.2 under the true parameters."""
    x2 = 0.2
    a = math.exp(0.8 * x2 / (0.8 + x2))
    x1 = 10 * R_TRUE[0] * a / (1 + 10 * R_TRUE[0] * a)
    x_ref = np.array([x1, x2])
    u_ref = np.array([0.1 * x2 - 0.1 * R_TRUE[1] * (1 - x1) * a])
    assert np.allclose(np.array(model.step(x_ref, u_ref, R_TRUE)).ravel(), x_ref, atol=1e-14)
    return x_ref, u_ref


def test_files_are_written(exported):
    for path in (exported.source, exported.header, exported.example, exported.makefile):
        assert path.is_file() and path.stat().st_size > 0
    header = exported.header.read_text()
    assert ("int ccm_control(const double *x, const double *x_ref, const double *u_ref,\n"
            "                const double *r_hat, double *u);") in header
    for name, value in RETURN_CODES.items():
        assert f"#define {name} {value}" in header
    source = exported.source.read_text()
    assert "#include <math.h>" in source and "malloc" not in source


@needs_cc
def test_c_agrees_with_python_on_random_points(cstr, c_controller, python_controller):
    rng = np.random.default_rng(2024)
    worst_u = worst_z = worst_e = 0.0
    steps = []
    for _ in range(1000):
        x, x_ref = rng.uniform(*cstr.state_box.T), rng.uniform(*cstr.state_box.T)
        u_ref, r_hat = rng.uniform(*cstr.input_box.T), rng.uniform(*cstr.parameter_box.T)
        py = python_controller.control(x, x_ref, u_ref, r_hat)
        c = c_controller.control(x, x_ref, u_ref, r_hat)
        assert py.success and not py.fallback
        assert c.code == RETURN_CODES["CCM_OK"]
        assert np.all(c.u >= cstr.input_box[:, 0]) and np.all(c.u <= cstr.input_box[:, 1])
        worst_u = max(worst_u, np.abs(c.u - py.u).max())
        worst_z = max(worst_z, np.abs(c.interior - py.interior).max())
        worst_e = max(worst_e, abs(c.energy - py.energy))
        steps.append(c.newton_steps)
    assert worst_u <= 1e-8, worst_u
    assert worst_z <= 1e-7 and worst_e <= 1e-10, (worst_z, worst_e)
    assert max(steps) <= ExportSettings().max_newton_steps // 2


@needs_cc
def test_x_equal_to_reference_is_exact(cstr, c_controller):
    x_ref, u_ref = reference_point(cstr)
    c = c_controller.control(x_ref, x_ref.copy(), u_ref, R_TRUE)
    assert c.code == 0 and np.array_equal(c.u, u_ref) and c.energy == 0.0


@needs_cc
def test_closed_loop_trajectories_agree(cstr, c_controller, python_controller):
    x_ref, u_ref = reference_point(cstr)
    x_py = x_c = np.array([0.6, 0.01])  # the paper's initial state
    worst = 0.0
    python_controller.reset()
    for _ in range(30):
        u_py = python_controller.control(x_py, x_ref, u_ref, R_TRUE).u
        res = c_controller.control(x_c, x_ref, u_ref, R_TRUE)
        assert res.code == 0
        x_py = np.array(cstr.step(x_py, u_py, R_TRUE)).ravel()
        x_c = np.array(cstr.step(x_c, res.u, R_TRUE)).ravel()
        worst = max(worst, np.abs(x_py - x_c).max())
    assert worst <= 1e-8, worst
    assert np.abs(x_c - x_ref).max() < 0.02  # and the loop does track the reference


class _Recorder:
    """Passes calls to a controller and keeps its results."""

    def __init__(self, inner):
        self.inner, self.results = inner, []

    def reset(self):
        self.results.clear()
        self.inner.reset()

    def control(self, x, x_ref, u_ref, r_hat):
        res = self.inner.control(x, x_ref, u_ref, r_hat)
        self.results.append(res)
        return res


@needs_cc
def test_paper_scenario_closed_loop_with_c_controller(c_controller, python_controller):
    # the paper scenario through closed_loop.simulate, estimator (MHE) on, once
    # with the Python controller and once with the C one; estimator and
    # reference generator are shared, so differences come from the controller
    scenario = load_scenario(PAPER)
    model = scenario.model
    estimator = MovingHorizonEstimator(model, scenario.horizon,
                                       MheSettings(prior_weight=scenario.prior_weight))
    reference = ReferenceGenerator(model, weights=scenario.reference_weights)
    c_rec = _Recorder(CClosedLoopController(c_controller))
    py_rec = _Recorder(python_controller)
    loop_c = simulate_scenario(scenario, c_rec, estimator=estimator, reference=reference)
    loop_py = simulate_scenario(scenario, py_rec, estimator=estimator, reference=reference)
    assert loop_c.u.shape[0] == loop_py.u.shape[0] == scenario.steps  # the full run
    assert len(c_rec.results) == scenario.steps
    assert all(r.code == RETURN_CODES["CCM_OK"] for r in c_rec.results)
    assert loop_c.faults == loop_py.faults
    assert loop_py.faults["geodesic_fallback"] == 0
    assert np.abs(loop_c.x - loop_py.x).max() <= 1e-8
    assert np.abs(loop_c.u - loop_py.u).max() <= 1e-8
    assert np.abs(loop_c.estimate - loop_py.estimate).max() <= 1e-8
    assert np.abs(loop_c.distance - loop_py.distance).max() <= 1e-8
    assert np.array_equal(loop_c.saturated, loop_py.saturated)
    # the metric is state dependent: the geodesics are not straight lines
    assert max(np.abs(r.interior).max() for r in c_rec.results) > 5e-3  # 0.019 here
    # and the run is a meaningful one: the estimate and the state converge
    assert np.abs(loop_c.estimate[-1] - scenario.true_parameter).max() < 1e-3
    assert np.abs(loop_c.x[-1] - loop_c.x_ref[-1]).max() < 1e-3


@needs_cc
def test_closed_loop_adapter_flags(cstr, exported, c_controller, python_controller):
    adapter = CClosedLoopController(c_controller)
    lo, hi = cstr.input_box[:, 0], cstr.input_box[:, 1]
    rng = np.random.default_rng(11)
    saturated = 0
    for _ in range(200):
        x, x_ref = rng.uniform(*cstr.state_box.T), rng.uniform(*cstr.state_box.T)
        u_ref, r_hat = rng.uniform(*cstr.input_box.T), rng.uniform(*cstr.parameter_box.T)
        c = adapter.control(x, x_ref, u_ref, r_hat)
        py = python_controller.control(x, x_ref, u_ref, r_hat)
        assert c.code == 0 and not c.fallback
        assert c.saturated == py.saturated
        assert np.abs(c.u_unsaturated - py.u_unsaturated).max() <= 1e-8
        assert abs(c.distance - py.distance) <= 1e-8
        saturated += c.saturated
    assert saturated >= 5  # the saturation branch is exercised (8 of 200 with this seed)
    x_ref, u_ref = reference_point(cstr)
    same = adapter.control(x_ref, x_ref, u_ref, R_TRUE)
    assert same.code == 0 and same.distance == 0.0 and not same.saturated
    assert np.array_equal(same.u, u_ref)
    bad = adapter.control([np.nan, 0.1], x_ref, u_ref, R_TRUE)
    assert bad.code == RETURN_CODES["CCM_ERR_NONFINITE_INPUT"] and not bad.fallback
    assert np.isnan(bad.distance) and np.all((bad.u >= lo) & (bad.u <= hi))
    overflow = adapter.control([1e308, 1e308], [-1e308, -1e308], u_ref, R_TRUE)
    assert overflow.fallback and overflow.code & ~OUTSIDE_BOX_FLAG in (2, 3)
    assert overflow.outside_box and overflow.code & OUTSIDE_BOX_FLAG
    assert np.all(np.isfinite(overflow.u)) and np.all((overflow.u >= lo) & (overflow.u <= hi))
    adapter.reset()  # a no-op, for simulate
    with pytest.raises(ValueError, match="diagnostics"):
        CClosedLoopController(CController(exported.directory / "libccm_controller.so", cstr))


@needs_cc
def test_closed_loop_adapter_build(cstr, tmp_path):
    x, r = ca.SX.sym("x", 2), ca.SX.sym("r", 2)
    M = ca.vertcat(ca.horzcat(1 + 0.5 * ca.tanh(x[0]) ** 2 + 0.1 * r[0], 0.2 * ca.sin(x[1])),
                   ca.horzcat(0.2 * ca.sin(x[1]), 2 + ca.cos(x[0])))
    metric = ca.Function("metric", [x, r], [M, ca.horzcat(-0.5 * r[1], -1.0 + 0 * x[0])])
    geo = GeodesicSettings(degree=3, nodes=3)
    adapter = CClosedLoopController.build(cstr, metric, geo, directory=tmp_path)
    assert (tmp_path / "libccm_controller.so").is_file()
    python = GeodesicController(cstr, metric, geo)
    x_ref, u_ref = reference_point(cstr)
    for x in ([0.8, 0.3], [0.95, 0.1], [0.5, 0.45]):
        c, py = adapter.control(x, x_ref, u_ref, R_TRUE), python.control(x, x_ref, u_ref, R_TRUE)
        assert c.code == 0 and np.abs(c.u - py.u).max() <= 1e-8
        assert abs(c.distance - py.distance) <= 1e-8
    temporary = CClosedLoopController.build(cstr, metric, geo)  # in a temporary folder
    assert temporary.control([0.8, 0.3], x_ref, u_ref, R_TRUE).code == 0


@needs_cc
def test_command_line_with_scenario(metric, tmp_path, monkeypatch, capsys):
    metric_file = tmp_path / "metric.casadi"
    metric.save(str(metric_file))
    out = tmp_path / "c"
    assert main([str(PAPER), "--metric", str(metric_file), "--out", str(out)]) == 0
    exe = tmp_path / "example"
    build = subprocess.run([CC, "-std=c99", "-O0", "-Wall", "-Wextra", "-Werror", "-pedantic", "-o",
                            str(exe), str(out / "example_main.c"), str(out / "ccm_controller.c"),
                            "-I", str(out), "-lm"], capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    run = subprocess.run([str(exe)], input="0.8 0.3 0.936 0.2 0.0 1.25 1.375\n",
                         capture_output=True, text=True, timeout=30)
    assert run.returncode == 0 and run.stdout.split()[0] == "0"
    # the metric defaults to reports/NAME/metric.casadi, relative to the working folder
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["paper_example", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "reports/paper_example/metric.casadi" in err
    assert "python -m ccm_casadi.run paper_example" in err
    (tmp_path / "reports" / "paper_example").mkdir(parents=True)
    metric.save(str(tmp_path / "reports" / "paper_example" / "metric.casadi"))
    out2 = tmp_path / "c2"
    assert main(["paper_example", "--out", str(out2)]) == 0
    assert (out2 / "ccm_controller.c").read_text() == (out / "ccm_controller.c").read_text()
    assert main([str(PAPER), "--metric", str(tmp_path / "missing.casadi"),
                 "--out", str(out)]) == 2
    assert main([str(PAPER), "--model", str(ROOT / "problems" / "cstr.py"), "--metric",
                 str(metric_file), "--out", str(out)]) == 2
    assert main(["no_such_scenario", "--out", str(out)]) == 2


def test_command_line_never_overwrites_a_users_file(metric, tmp_path, capsys):
    """Found by a review: a user's Makefile in --out was replaced, an existing file as --out
    gave a traceback, and a failed export left the header of one export with the source of
    another."""
    metric_file = tmp_path / "metric.casadi"
    metric.save(str(metric_file))
    args = [str(PAPER), "--metric", str(metric_file), "--out"]
    mine = tmp_path / "project"
    mine.mkdir()
    (mine / "Makefile").write_text("my makefile\n")
    afile = tmp_path / "afile"
    afile.write_text("mine\n")
    for out in (mine, afile, afile / "sub"):
        capsys.readouterr()
        assert main([*args, str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and err.startswith("error: --out"), err
    assert (mine / "Makefile").read_text() == "my makefile\n" and afile.read_text() == "mine\n"
    assert sorted(p.name for p in mine.iterdir()) == ["Makefile"]
    # a previous export is replaced as a whole, and nothing is left beside it
    out = tmp_path / "c"
    assert main([*args, str(out)]) == 0
    assert main([*args, str(out), "--degree", "5", "--nodes", "6"]) == 0
    assert "a degree-5 Chebyshev" in (out / "ccm_controller.h").read_text()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "c", "metric.casadi",
                                                          "project"]


@pytest.mark.parametrize("option", [["--max-newton-steps", "99999999999999999999"],
                                    ["--degree", "1000", "--nodes", "1000"]])
def test_command_line_refuses_settings_the_c_kernel_cannot_run(metric, tmp_path, capsys,
                                                               option):
    """Found by a review: a Newton cap beyond a C int never ended the loop, and a degree of
    1 000 wrote a kernel that overflowed the stack at its first call."""
    metric_file = tmp_path / "metric.casadi"
    metric.save(str(metric_file))
    out = tmp_path / "c"
    assert main([str(PAPER), "--metric", str(metric_file), "--out", str(out), *option]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1 and not out.exists()


def _outside_boxes(model, row):
    """Whether x, x_ref (state box) or r_hat (parameter box) of an input row leaves its box."""
    n, m = model.n, model.m
    sx, rp = model.state_box, model.parameter_box
    x, x_ref, r_hat = row[:n], row[n:2 * n], row[2 * n + m:]
    inside = (np.all((x >= sx[:, 0]) & (x <= sx[:, 1]))
              and np.all((x_ref >= sx[:, 0]) & (x_ref <= sx[:, 1]))
              and np.all((r_hat >= rp[:, 0]) & (r_hat <= rp[:, 1])))
    return not inside


def _sanitizer_inputs(model, rng):
    n, m, l = model.n, model.m, model.l
    lo = np.concatenate([model.state_box[:, 0], model.state_box[:, 0], model.input_box[:, 0],
                         model.parameter_box[:, 0]])
    hi = np.concatenate([model.state_box[:, 1], model.state_box[:, 1], model.input_box[:, 1],
                         model.parameter_box[:, 1]])
    rows, kinds = [], []
    for _ in range(150):
        rows.append(rng.uniform(lo, hi))
        kinds.append("inside")
    for _ in range(10):
        row = rng.uniform(lo, hi)
        row[n:2 * n] = row[:n]
        rows.append(row)
        kinds.append("same")
    extremes = [1e300, -1e300, 1e154, -1e154, 1e10, -1e10, 5e-324, -0.0, 1e-300, 3.0, -3.0]
    for _ in range(120):
        row = rng.uniform(lo, hi)
        idx = rng.choice(row.size, size=rng.integers(1, row.size + 1), replace=False)
        row[idx] = rng.choice(extremes, size=idx.size)
        rows.append(row)
        kinds.append("extreme")
    for sign in (1.0, -1.0):  # x - x_ref overflows to inf: even the straight line fails
        row = rng.uniform(lo, hi)
        row[:n], row[n:2 * n] = sign * 1e308, -sign * 1e308
        rows.append(row)
        kinds.append("overflow")
    for bad in (np.nan, np.inf, -np.inf):
        for i in range(2 * n + m + l):
            row = rng.uniform(lo, hi)
            row[i] = bad
            rows.append(row)
            kinds.append("nonfinite")
    return np.array(rows), kinds


@needs_cc
def test_sanitizer_build_survives_bad_inputs(cstr, exported, tmp_path):
    exe = tmp_path / "example_asan"
    cmd = [CC, "-std=c99", "-O1", "-g", "-fno-omit-frame-pointer",
           "-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-o", str(exe),
           str(exported.example), str(exported.source), "-I", str(exported.directory), "-lm"]
    build = subprocess.run(cmd, capture_output=True, text=True)
    if build.returncode != 0 and "asan" in build.stderr.lower():
        pytest.skip(f"the compiler has no AddressSanitizer runtime: {build.stderr[:200]}")
    assert build.returncode == 0, build.stderr
    rows, kinds = _sanitizer_inputs(cstr, np.random.default_rng(7))
    text = "\n".join(" ".join(repr(float(v)) for v in row) for row in rows) + "\n"
    env = dict(os.environ, ASAN_OPTIONS="abort_on_error=0:detect_leaks=1",
               UBSAN_OPTIONS="print_stacktrace=1:halt_on_error=1")
    run = subprocess.run([str(exe)], input=text, capture_output=True, text=True, env=env,
                         timeout=120)
    assert run.returncode == 0 and run.stderr == "", run.stderr[-3000:]
    lines = run.stdout.splitlines()
    assert len(lines) == len(rows)
    lo, hi = cstr.input_box[:, 0], cstr.input_box[:, 1]
    n, m = cstr.n, cstr.m
    flagged = 0
    for row, kind, line in zip(rows, kinds, lines, strict=True):
        code, *u = line.split()
        code, u = int(code), np.array([float(v) for v in u])
        assert u.size == m and np.all(np.isfinite(u)) and np.all((u >= lo) & (u <= hi)), line
        assert code in (0, 1, 2, 3, 4, 6, 7)
        solve = code & ~OUTSIDE_BOX_FLAG
        if kind == "inside":
            assert code == 0
        elif kind == "same":
            assert code == 0 and np.array_equal(u, np.clip(row[2 * n:2 * n + m], lo, hi))
        elif kind == "nonfinite":
            assert code == RETURN_CODES["CCM_ERR_NONFINITE_INPUT"]
        elif kind == "overflow":
            assert solve in (RETURN_CODES["CCM_ERR_NOT_CONVERGED"],
                             RETURN_CODES["CCM_ERR_NONFINITE_CONTROL"])
        if kind != "nonfinite":  # the flag is set exactly for an input outside its box
            assert bool(code & OUTSIDE_BOX_FLAG) == _outside_boxes(cstr, row), (row, code)
            flagged += bool(code & OUTSIDE_BOX_FLAG)
    assert flagged >= 50  # most of the extreme rows leave a box


@needs_cc
def test_command_line_and_makefile(cstr, metric, tmp_path):
    metric_file = tmp_path / "metric.casadi"
    metric.save(str(metric_file))
    out = tmp_path / "c"
    assert main(["--model", str(ROOT / "problems" / "cstr.py"), "--metric", str(metric_file),
                 "--out", str(out)]) == 0
    assert (out / "ccm_controller.c").is_file() and (out / "Makefile").is_file()
    assert main(["--out", str(out)]) == 2  # no metric: a one-line error, status 2
    assert main(["--metric", str(tmp_path / "missing.casadi"), "--out", str(out)]) == 2
    if shutil.which("make") is None:
        return
    build = subprocess.run(["make", "-s", "example"], cwd=out, capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    x_ref, u_ref = reference_point(cstr)
    point = np.concatenate([[0.8, 0.3], x_ref, u_ref, R_TRUE])
    text = " ".join(repr(float(v)) for v in point) + "\n"
    run = subprocess.run(["./example"], cwd=out, input=text, capture_output=True, text=True,
                         timeout=30)
    assert run.returncode == 0 and run.stderr == ""
    code, u = run.stdout.split()
    py = GeodesicController(cstr, ca.Function.load(str(metric_file))).control(
        point[:2], x_ref, u_ref, R_TRUE)
    assert int(code) == 0 and abs(float(u) - py.u[0]) <= 1e-8


@needs_cc
def test_libm_tanh_build_agrees_too(cstr, metric, python_controller, tmp_path):
    exported = export_controller(cstr, metric, ExportSettings(fast_tanh=False), tmp_path)
    assert "ccm_tanh" not in exported.source.read_text()
    c = CController(build_shared_library(exported), cstr)
    rng = np.random.default_rng(5)
    for _ in range(100):
        x, x_ref = rng.uniform(*cstr.state_box.T), rng.uniform(*cstr.state_box.T)
        u_ref, r_hat = rng.uniform(*cstr.input_box.T), rng.uniform(*cstr.parameter_box.T)
        res = c.control(x, x_ref, u_ref, r_hat)
        assert res.code == 0
        assert np.abs(res.u - python_controller.control(x, x_ref, u_ref, r_hat).u).max() <= 1e-8


def test_mx_metric_and_settings_validation(cstr):
    x, r = ca.MX.sym("x", 2), ca.MX.sym("r", 2)
    M = ca.vertcat(ca.horzcat(1 + 0.5 * ca.tanh(x[0]) ** 2 + 0.1 * r[0], 0.2 * ca.sin(x[1])),
                   ca.horzcat(0.2 * ca.sin(x[1]), 2 + ca.cos(x[0])))
    metric = ca.Function("metric", [x, r], [M, ca.horzcat(-0.5 * r[1], -1.0 + 0 * x[0])])
    files = generate_sources(cstr, metric, GeodesicSettings(degree=3, nodes=3))
    assert set(files) == {"ccm_controller.h", "ccm_controller.c", "example_main.c", "Makefile"}
    assert "#define NZ 4" in files["ccm_controller.c"]
    for bad in (dict(max_newton_steps=0), dict(solution_tol=0.0), dict(armijo=0.7)):
        with pytest.raises(ValueError):
            ExportSettings(**bad)


# ---------------------------------------------------------------- the refactoring
def _mx_metric():
    x, r = ca.MX.sym("x", 2), ca.MX.sym("r", 2)
    M = ca.vertcat(ca.horzcat(1 + 0.5 * ca.tanh(x[0]) ** 2 + 0.1 * r[0], 0.2 * ca.sin(x[1])),
                   ca.horzcat(0.2 * ca.sin(x[1]), 2 + ca.cos(x[0])))
    return ca.Function("metric", [x, r], [M, ca.horzcat(-0.5 * r[1], -1.0 + 0 * x[0])])


def _three_state_model():
    def dynamics(x, r):
        f = ca.vertcat(x[0] + 0.1 * x[1], x[1] - 0.1 * r[0] * ca.sin(x[0]), 0.9 * x[2])
        g = ca.vertcat(ca.horzcat(0, 0), ca.horzcat(0.1, 0), ca.horzcat(0, 0.1 * (1 + x[0] ** 2)))
        return f, g
    return Model(dynamics, [[-1, 1], [-2, 2], [-1, 1]], [[-1, 1], [-0.5, 2]], [[0.5, 1.5]],
                 0.1, name="three_state")


def reference_cases(cstr):
    """The cases whose output of the former ``export_c.py`` is recorded in tests/fixtures.

    ``manifest.json`` holds the SHA-256 of each file the one-module generator
    (before the split into ``ccm_casadi.codegen``) wrote for these cases, with
    the box check off (it did not exist then); ``cstr_mx_d3/`` holds its files.
    """
    old = dict(check_boxes=False)
    return {
        "cstr_default": (cstr, random_mlp_metric(2, 1, 2, seed=1, k_offset=K_OFFSET),
                         ExportSettings(**old)),
        "cstr_libm_tanh": (cstr, random_mlp_metric(2, 1, 2, seed=4, hidden=(5, 5)),
                           ExportSettings(fast_tanh=False, max_newton_steps=7,
                                          solution_tol=1e-9, chord_tol=0.0, grad_tol=1e-12,
                                          max_backtracks=5, armijo=0.25, cflags="-O3", **old)),
        "cstr_mx_d3": (cstr, _mx_metric(),
                       ExportSettings(geodesic=GeodesicSettings(degree=3, nodes=3), **old)),
        "three_state_cc": (_three_state_model(), random_mlp_metric(3, 2, 1, seed=3, hidden=(4,)),
                           ExportSettings(geodesic=GeodesicSettings(
                               degree=3, nodes=5, quadrature="clenshaw-curtis"), **old)),
    }


def _sha(text):
    return hashlib.sha256(text.encode()).hexdigest()


def _without_kernels(files, model, metric):
    """The C source with CasADi's kernels (and its version) cut out, for another CasADi."""
    from ccm_casadi.codegen.kernels import node_kernels

    m = metric.expand() if metric.is_a("MXFunction") else metric
    kernels = node_kernels(m, model.n, model.l)[1]
    source = files["ccm_controller.c"]
    assert source.count(kernels) == 1
    source = source.replace(kernels, "").replace(f"(CasADi {ca.__version__})", "(CasADi)")
    return {**files, "ccm_controller.c": source}


#: The one change to the former generator's output: CasADi's kernels are wrapped in a
#: GCC/Clang pragma that silences -Wunused-parameter for them (their work arguments).
PRAGMA_OPEN = ("/* The kernels share CasADi's one signature, whose work arguments some leave "
               "unused. */\n#if defined(__GNUC__)\n#pragma GCC diagnostic push\n"
               "#pragma GCC diagnostic ignored \"-Wunused-parameter\"\n#endif\n")
PRAGMA_CLOSE = "\n#if defined(__GNUC__)\n#pragma GCC diagnostic pop\n#endif\n"


def _without_pragma(files):
    source = files["ccm_controller.c"]
    assert source.count(PRAGMA_OPEN) == 1 and source.count(PRAGMA_CLOSE) == 1
    return {**files, "ccm_controller.c": source.replace(PRAGMA_OPEN, "").replace(
        PRAGMA_CLOSE, "")}


def test_output_is_byte_identical_to_the_former_generator(cstr):
    manifest = json.loads((FIXTURES / "manifest.json").read_text())
    same_casadi = manifest["casadi"] == ca.__version__
    cases = reference_cases(cstr)
    assert set(cases) == set(manifest["exact"])
    for name, (model, metric, settings) in cases.items():
        files = _without_pragma(generate_sources(model, metric, settings))
        if same_casadi:  # the whole files, CasADi's kernels included
            assert {f: _sha(t) for f, t in files.items()} == manifest["exact"][name], name
        stripped = _without_kernels(files, model, metric)
        assert {f: _sha(t) for f, t in stripped.items()} == manifest["without_kernels"][name]
        if name == "cstr_mx_d3" and same_casadi:
            for f, text in files.items():
                assert text == (FIXTURES / name / f).read_text(), f


def test_box_check_only_adds_code(cstr, metric):
    on = generate_sources(cstr, metric, ExportSettings())
    off = generate_sources(cstr, metric, ExportSettings(check_boxes=False))
    assert on["example_main.c"] == off["example_main.c"] and on["Makefile"] == off["Makefile"]
    assert "#define CCM_FLAG_OUTSIDE_BOX 4" in on["ccm_controller.h"]
    assert "x1 in [0.1, 1.1], x2 in [-0.1, 1.1]" in on["ccm_controller.h"]
    assert "CCM_FLAG_OUTSIDE_BOX" not in off["ccm_controller.h"] + off["ccm_controller.c"]
    old_lines = off["ccm_controller.c"].splitlines()
    old_set = set(old_lines)
    kept = [line for line in on["ccm_controller.c"].splitlines() if line in old_set]
    assert len(kept) >= len(old_lines) - 2  # two return lines replaced, the rest added


def test_templates_are_package_data():
    from importlib import resources

    templates = resources.files("ccm_casadi.codegen").joinpath("templates")
    names = {p.name for p in templates.iterdir()}
    assert {"ccm_controller.h.in", "ccm_controller.c.in", "driver.c.in",
            "example_main.c.in", "Makefile.in"} <= names
    assert not any("{{" in templates.joinpath(n).read_text() for n in names)
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert '"ccm_casadi.codegen"' in pyproject and "templates/*.in" in pyproject


def test_codegen_imports_no_command_line_module():
    code = ("import sys, ccm_casadi.codegen, ccm_casadi.export_c; "
            "print(sorted(m for m in sys.modules if m in ('ccm_casadi.run', 'ccm_casadi.report')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT)
    assert out.stdout.strip() == "[]"


def test_codegen_functions_are_short():
    package = Path(ccm_casadi.codegen.__file__).parent
    for path in package.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                assert length <= 80, f"{path.name}:{node.name} has {length} lines"


# ------------------------------------------------------------------- build errors
def test_compiler_failure_raises_build_error(cstr, metric, tmp_path):
    exported = export_controller(cstr, metric, ExportSettings(), tmp_path)
    if CC is not None:
        exported.source.write_text(exported.source.read_text() + "\nint broken( {\n")
        with pytest.raises(BuildError) as info:
            build_shared_library(exported)
        message = str(info.value)
        assert "\n" not in message and "error" in message and "ccm_controller.c" in message
        assert isinstance(info.value, CcmError) and "broken" in info.value.stderr
    with pytest.raises(BuildError, match="not found"):
        build_shared_library(exported, cc="no-such-compiler-ccm")


# --------------------------------------------------------- inputs outside the boxes
@needs_cc
def test_inputs_outside_the_boxes_are_flagged(cstr, c_controller, python_controller, exported):
    lo, hi = cstr.input_box[:, 0], cstr.input_box[:, 1]
    sx, rp = cstr.state_box, cstr.parameter_box
    x_ref, u_ref = reference_point(cstr)
    x, r = np.array([0.8, 0.3]), R_TRUE.copy()
    assert c_controller.control(x, x_ref, u_ref, r).code == RETURN_CODES["CCM_OK"]
    corner = c_controller.control(sx[:, 1], sx[:, 0], u_ref, rp[:, 0])  # bounds are inside
    assert corner.code == 0 and not corner.outside_box
    plain = CController(exported.directory / "libccm_controller.so", cstr)  # no diagnostics
    cases = []
    for far in (1e-9, 0.05, 1e3, 1e300):
        for sign, side in ((1.0, 1), (-1.0, 0)):
            value = sx[0, side] + sign * far
            cases.append(([value, x[1]], x_ref, r))
            cases.append((x, [x_ref[0], sx[1, side] + sign * far], r))
            cases.append((x, x_ref, [rp[0, side] + sign * far, r[1]]))
    for args in cases:
        res = c_controller.control(args[0], args[1], u_ref, args[2])
        assert res.code & OUTSIDE_BOX_FLAG and res.outside_box, (args, res.code)
        assert res.solve_code in (0, 2, 3)
        assert np.all(np.isfinite(res.u)) and np.all((res.u >= lo) & (res.u <= hi))
        assert plain.control(args[0], args[1], u_ref, args[2]).code == res.code
        if res.solve_code == 0 and max(np.abs(np.concatenate(args)).max(), 0) < 2:
            # slightly outside: the control is the one computed without the flag
            py = python_controller.control(args[0], args[1], u_ref, args[2])
            assert np.abs(res.u - py.u).max() <= 1e-8
            assert getattr(py, "outside_box", True)  # the Python controller flags it too
    nan = c_controller.control([np.nan, 0.3], x_ref, u_ref, r)
    assert nan.code == RETURN_CODES["CCM_ERR_NONFINITE_INPUT"] and not nan.outside_box
    assert np.all(np.isfinite(nan.u)) and np.all((nan.u >= lo) & (nan.u <= hi))
    adapter = CClosedLoopController(c_controller)
    step = adapter.control([1e300, 0.3], x_ref, u_ref, r)
    assert step.outside_box and np.all(np.isfinite(step.u))
    assert not adapter.control(x, x_ref, u_ref, r).outside_box


@needs_cc
def test_box_check_can_be_switched_off(cstr, metric, tmp_path):
    exported = export_controller(cstr, metric, ExportSettings(check_boxes=False), tmp_path)
    c = CController(build_shared_library(exported, diagnostics=False), cstr)
    x_ref, u_ref = reference_point(cstr)
    assert c.control([1.5, 0.3], x_ref, u_ref, R_TRUE).code == 0


# ------------------------------------------------------------- corrupt metric file
def test_corrupt_metric_file_gives_one_line(metric, tmp_path, capsys):
    good = tmp_path / "good.casadi"
    metric.save(str(good))
    data = good.read_bytes()
    out = tmp_path / "c"
    for name, content in (("empty", b""), ("garbage", b"not a casadi file\x00\x01\x02"),
                          ("truncated", data[:len(data) // 2]), ("head", data[:10])):
        path = tmp_path / f"{name}.casadi"
        path.write_bytes(content)
        with pytest.raises(CacheError, match=name):
            ccm_casadi.codegen.load_metric(path)
        capsys.readouterr()
        assert main([str(PAPER), "--metric", str(path), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(path) in err, err
        assert "Assertion" not in err and ".cpp" not in err and "casadi/core" not in err
    wrong = tmp_path / "wrong_shape.casadi"
    random_mlp_metric(3, 1, 2, seed=0).save(str(wrong))
    assert main([str(PAPER), "--metric", str(wrong), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(wrong) in err
    assert "refused for plant" in err and "must be (2, 1)" in err
    assert not out.exists()


def test_module_commands(metric, tmp_path):
    bad = tmp_path / "bad.casadi"
    bad.write_bytes(b"\x00" * 64)
    run = subprocess.run([sys.executable, "-m", "ccm_casadi.export_c", str(PAPER), "--metric",
                          str(bad), "--out", str(tmp_path / "c")], capture_output=True,
                         text=True, cwd=ROOT)
    assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1, run.stderr
    assert str(bad) in run.stderr and "Assertion" not in run.stderr
    good = tmp_path / "metric.casadi"
    metric.save(str(good))
    run = subprocess.run([sys.executable, "-m", "ccm_casadi.codegen", str(PAPER), "--metric",
                          str(good), "--out", str(tmp_path / "c")], capture_output=True,
                         text=True, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    assert (tmp_path / "c" / "ccm_controller.c").is_file()


def _constant_metric(M, K):
    x, r = ca.SX.sym("x", 2), ca.SX.sym("r", 2)
    return ca.Function("metric", [x, r], [ca.DM(M) + 0 * x[0], ca.DM(K) + 0 * r[0]])


@pytest.mark.parametrize("M, K, fault", [
    ([[1.0, 0.0], [0.0, np.nan]], [[0.0, 0.0]], "M is not finite"),
    ([[1.0, 2.0], [2.0, 1.0]], [[0.0, 0.0]], "M is not positive definite"),
    ([[1.0, 0.5], [0.0, 1.0]], [[0.0, 0.0]], "M is not symmetric"),
    ([[1.0, 0.0], [0.0, 1.0]], [[0.0, np.inf]], "K is not finite")])
def test_a_metric_that_cannot_be_a_metric_is_not_exported(cstr, tmp_path, capsys, M, K, fault):
    """Found by a review: a metric whose M was NaN or indefinite was exported with exit 0."""
    with pytest.raises(ValueError, match=f"metric: {fault}.* at x = "):
        generate_sources(cstr, _constant_metric(M, K))
    metric_file = tmp_path / "metric.casadi"
    _constant_metric(M, K).save(str(metric_file))
    out = tmp_path / "c"
    assert main([str(PAPER), "--metric", str(metric_file), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and fault in err and not out.exists()
    generate_sources(cstr, _constant_metric(np.eye(2), [[0.0, 0.0]]))  # a valid one passes
    # rounding on an entry near 0 is not asymmetry (the check is relative to M's size)
    generate_sources(cstr, _constant_metric([[2.0, 1e-17], [2e-17, 2.0]], [[0.0, 0.0]]))


def test_a_report_folders_metric_is_not_exported_for_another_plant(cstr, metric, tmp_path,
                                                                   capsys):
    """Found by a review: the paper's metric exported for any plant of the same sizes."""
    from ccm_casadi.network import MetricNetwork
    from ccm_casadi.pair import TrainedPair

    network = MetricNetwork.for_model(cstr, (4,))
    TrainedPair(network, network.initial_weights(0), key="k").save(tmp_path / "report", cstr)
    other = tmp_path / "other.py"
    other.write_text((ROOT / "problems" / "cstr.py").read_text().replace("ALPHA = 0.8",
                                                                         "ALPHA = 0.7"))
    assert load_model(other).n == cstr.n  # same sizes, another plant
    metric_file = tmp_path / "report" / "metric.casadi"
    assert main(["--model", str(ROOT / "problems" / "cstr.py"), "--metric", str(metric_file),
                 "--out", str(tmp_path / "c")]) == 0
    capsys.readouterr()
    assert main(["--model", str(other), "--metric", str(metric_file),
                 "--out", str(tmp_path / "c2")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "another plant" in err and "weights.npz" in err
    assert not (tmp_path / "c2").exists()
