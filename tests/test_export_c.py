"""Tests of the code-generated C controller (ccm_casadi.export_c, issue 5).

The C code is compiled with the system ``cc``; without a C compiler the tests
are skipped.
"""

import math
import os
import shutil
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from ccm_casadi.closed_loop import simulate
from ccm_casadi.export_c import (
    RETURN_CODES,
    CClosedLoopController,
    CController,
    ExportSettings,
    build_shared_library,
    export_controller,
    main,
)
from ccm_casadi.geodesic import GeodesicController, GeodesicSettings, random_mlp_metric
from ccm_casadi.mhe import MheSettings, MovingHorizonEstimator
from ccm_casadi.model import load_model
from ccm_casadi.reference import ReferenceGenerator
from ccm_casadi.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "problems" / "paper_example.toml"
CC = shutil.which("cc")
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler `cc` on PATH")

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
    lib = build_shared_library(exported, cflags=("-std=c99", "-O2", "-Wall", "-Werror",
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


def test_x_equal_to_reference_is_exact(cstr, c_controller):
    x_ref, u_ref = reference_point(cstr)
    c = c_controller.control(x_ref, x_ref.copy(), u_ref, R_TRUE)
    assert c.code == 0 and np.array_equal(c.u, u_ref) and c.energy == 0.0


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
    loop_c = simulate(scenario, c_rec, estimator=estimator, reference=reference)
    loop_py = simulate(scenario, py_rec, estimator=estimator, reference=reference)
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
    assert overflow.fallback and overflow.code in (2, 3)
    assert np.all(np.isfinite(overflow.u)) and np.all((overflow.u >= lo) & (overflow.u <= hi))
    adapter.reset()  # a no-op, for simulate
    with pytest.raises(ValueError, match="diagnostics"):
        CClosedLoopController(CController(exported.directory / "libccm_controller.so", cstr))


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


def test_command_line_with_scenario(metric, tmp_path, monkeypatch, capsys):
    metric_file = tmp_path / "metric.casadi"
    metric.save(str(metric_file))
    out = tmp_path / "c"
    assert main([str(PAPER), "--metric", str(metric_file), "--out", str(out)]) == 0
    exe = tmp_path / "example"
    build = subprocess.run([CC, "-std=c99", "-O0", "-Wall", "-Werror", "-pedantic", "-o",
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
    for row, kind, line in zip(rows, kinds, lines, strict=True):
        code, *u = line.split()
        code, u = int(code), np.array([float(v) for v in u])
        assert u.size == m and np.all(np.isfinite(u)) and np.all((u >= lo) & (u <= hi)), line
        assert code in RETURN_CODES.values()
        if kind == "inside":
            assert code == 0
        elif kind == "same":
            assert code == 0 and np.array_equal(u, np.clip(row[2 * n:2 * n + m], lo, hi))
        elif kind == "nonfinite":
            assert code == RETURN_CODES["CCM_ERR_NONFINITE_INPUT"]
        elif kind == "overflow":
            assert code in (RETURN_CODES["CCM_ERR_NOT_CONVERGED"],
                            RETURN_CODES["CCM_ERR_NONFINITE_CONTROL"])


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
    from ccm_casadi.export_c import generate_sources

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
