"""Tests of the plant model (ccm_casadi.model): exact Jacobians, loading, affinity in r."""

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from ccm_casadi.errors import ModelError
from ccm_casadi.model import Model, load_model

ROOT = Path(__file__).resolve().parents[1]
CSTR = ROOT / "problems" / "cstr.py"


@pytest.fixture(scope="module")
def cstr():
    return load_model(CSTR)


def central_differences(model, x, u, r, h=1e-6):
    """``∂x+/∂x`` and ``∂x+/∂u`` of ``model.step`` by central differences."""
    def step(xv, uv):
        return np.array(model.step(xv, uv, r)).ravel()

    A = np.zeros((model.n, model.n))
    B = np.zeros((model.n, model.m))
    for j in range(model.n):
        e = np.zeros(model.n)
        e[j] = h
        A[:, j] = (step(x + e, u) - step(x - e, u)) / (2 * h)
    for j in range(model.m):
        e = np.zeros(model.m)
        e[j] = h
        B[:, j] = (step(x, u + e) - step(x, u - e)) / (2 * h)
    return A, B


def test_jacobians_match_finite_differences_of_the_step(cstr):
    rng = np.random.default_rng(0)
    for _ in range(25):
        x = rng.uniform(cstr.state_box[:, 0], cstr.state_box[:, 1])
        u = rng.uniform(cstr.input_box[:, 0], cstr.input_box[:, 1])
        r = rng.uniform(cstr.parameter_box[:, 0], cstr.parameter_box[:, 1])
        x_next, A, B = (np.array(v) for v in cstr.linearisation(x, u, r))
        assert A.shape == (2, 2) and B.shape == (2, 1)
        np.testing.assert_allclose(x_next.ravel(), np.array(cstr.step(x, u, r)).ravel(),
                                   rtol=0, atol=0)
        A_fd, B_fd = central_differences(cstr, x, u, r)
        np.testing.assert_allclose(A, A_fd, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(B, B_fd, rtol=1e-6, atol=1e-9)


def test_cstr_step_is_the_paper_equation(cstr):
    """One hand-evaluated step of the paper's CSTR (α = 0.8, ζ = 0.1, 0.1 h)."""
    x, u, r = np.array([0.6, 0.01]), 0.3, np.array([1.25, 1.375])
    arr = np.exp(0.8 * x[1] / (0.8 + x[1]))
    expected = [0.9 * x[0] + 0.1 * r[0] * (1 - x[0]) * arr + 0.1 * 0.9 * x[0],
                0.9 * x[1] + 0.1 * r[1] * (1 - x[0]) * arr + u]
    np.testing.assert_allclose(np.array(cstr.step(x, u, r)).ravel(), expected, rtol=1e-14)
    assert (cstr.n, cstr.m, cstr.l) == (2, 1, 2)
    assert cstr.dt == 0.1 and cstr.time_unit == "h"


def test_load_model_sets_the_source_hash(cstr, tmp_path):
    assert len(cstr.source_hash) == 64
    copy = tmp_path / "cstr_copy.py"
    copy.write_text(CSTR.read_text() + "\n# edited\n")
    assert load_model(copy).source_hash != cstr.source_hash
    assert load_model(CSTR).source_hash == cstr.source_hash


def test_missing_file_is_refused(tmp_path):
    path = tmp_path / "no_such_plant.py"
    with pytest.raises(ModelError, match="does not exist") as info:
        load_model(path)
    assert str(path) in str(info.value)


def test_a_folder_or_a_file_that_is_not_python_is_refused(tmp_path):
    """Found by a review: README.md gave an AttributeError, a folder "does not exist"."""
    text = tmp_path / "plant.txt"
    text.write_text("model = 3\n")
    for path, words in ((text, "not a Python file"), (tmp_path, "is a folder")):
        with pytest.raises(ModelError, match=words) as info:
            load_model(path)
        assert str(path) in str(info.value)


def test_file_without_model_is_refused(tmp_path):
    path = tmp_path / "plant.py"
    path.write_text("plant = 3\n")
    with pytest.raises(ModelError, match="model") as info:
        load_model(path)
    assert str(path) in str(info.value)
    # a `model` that is not a Model is refused too
    path.write_text("model = {'n': 2}\n")
    with pytest.raises(ModelError, match=r"model = Model"):
        load_model(path)


def test_file_that_fails_to_import_is_refused(tmp_path):
    path = tmp_path / "broken.py"
    path.write_text("import casadi as ca\nmodel = (\n")
    with pytest.raises(ModelError, match="failed to load") as info:
        load_model(path)
    assert str(path) in str(info.value)


WRONG_SHAPES = """
import casadi as ca
from ccm_casadi.model import Model

def dynamics(x, r):
    return {f}, {g}

model = Model(dynamics=dynamics, state_box=[[0, 1], [0, 1]], input_box=[[-1, 1]],
              parameter_box=[[1, 2]], dt=0.1, name="wrong")
"""


@pytest.mark.parametrize("f, g, expected", [
    ("ca.vertcat(x[0], x[1], x[0])", "ca.vertcat(0, 1)",
     r"f has shape \(3, 1\), expected \(2, 1\)"),
    ("ca.vertcat(x[0], x[1])", "ca.SX.zeros(2, 2)", r"g has shape \(2, 2\), expected \(2, 1\)"),
    ("ca.vertcat(x[0], x[1])", "ca.vertcat(0, 1, 2)", r"g has shape \(3, 1\), expected \(2, 1\)"),
    ("x[5]", "ca.vertcat(0, 1)", "dynamics"),
])
def test_dynamics_with_wrong_shapes_is_refused(tmp_path, f, g, expected):
    path = tmp_path / "wrong.py"
    path.write_text(WRONG_SHAPES.format(f=f, g=g))
    with pytest.raises(ModelError, match=expected) as info:
        load_model(path)
    assert "wrong" in str(info.value)


def test_bad_boxes_are_refused():
    def dynamics(x, r):
        return x, ca.vertcat(0, 1)

    with pytest.raises(ModelError, match="state_box"):
        Model(dynamics, [[0, 1], [1, 0]], [[-1, 1]], [[0, 1]], 0.1)
    with pytest.raises(ModelError, match="parameter_box"):
        Model(dynamics, [[0, 1], [0, 1]], [[-1, 1]], [[0, np.inf]], 0.1)
    with pytest.raises(ModelError, match="dt"):
        Model(dynamics, [[0, 1], [0, 1]], [[-1, 1]], [[0, 1]], 0.0)


def toy(kind: str) -> Model:
    """A 2-state, 1-input, 2-parameter toy plant whose dependence on r is ``kind``."""
    def dynamics(x, r):
        if kind == "affine":  # A and B affine in r, x+ bilinear in (r, x)
            f = ca.vertcat(r[0] * x[0] + 0.1 * x[1], 0.5 * x[1] + r[1] * ca.sin(x[0]))
            g = ca.vertcat(0, 1 + r[0])
        elif kind == "square":  # r² multiplies the state: A quadratic in r
            f = ca.vertcat(r[0] ** 2 * x[0], 0.5 * x[1])
            g = ca.vertcat(0, 1)
        elif kind == "square_in_b":  # r² in the input matrix only
            f = ca.vertcat(0.5 * x[0], 0.5 * x[1])
            g = ca.vertcat(0, r[1] ** 2)
        elif kind == "cross":  # r1 r2 multiplies the state: mixed second derivative
            f = ca.vertcat(r[0] * r[1] * x[0], 0.5 * x[1])
            g = ca.vertcat(0, 1)
        elif kind == "additive":  # r² enters x+ but not A, B
            f = ca.vertcat(0.5 * x[0] + r[0] ** 2, 0.5 * x[1] + ca.exp(r[1]))
            g = ca.vertcat(0, 1)
        elif kind == "hidden_one":  # (sin² r + cos² r) x: structurally nonlinear, A affine
            f = ca.vertcat((ca.sin(r[0]) ** 2 + ca.cos(r[0]) ** 2) * x[0], 0.5 * x[1])
            g = ca.vertcat(0, 1)
        return f, g

    return Model(dynamics=dynamics, state_box=[[-1, 1], [-1, 1]], input_box=[[-1, 1]],
                 parameter_box=[[0.5, 1.5], [0.5, 1.5]], dt=1.0, name=kind)


def test_affine_in_parameter(cstr):
    assert cstr.affine_in_parameter() is True
    assert toy("affine").affine_in_parameter() is True
    assert toy("additive").affine_in_parameter() is True
    assert toy("hidden_one").affine_in_parameter() is True
    for kind in ("square", "square_in_b", "cross"):
        assert toy(kind).affine_in_parameter() is False, kind


def test_contains_and_clip(cstr):
    assert cstr.contains_state([0.6, 0.01])
    assert not cstr.contains_state([0.6, 1.2])
    assert cstr.contains_state([0.6, 1.2], tol=0.2)
    assert not cstr.contains_state([np.nan, 0.5])
    assert not cstr.contains_state([0.6])
    assert cstr.contains_parameter([1.25, 1.375])
    assert not cstr.contains_parameter([1.0, 1.375])
    np.testing.assert_array_equal(cstr.clip_input([2.5]), [1.0])
    np.testing.assert_array_equal(cstr.clip_input([-0.3]), [-0.3])


def _plant(f_extra="0", g_extra="0"):
    """The CSTR box with a term added to f[1] and to g[1] (CasADi expressions in x, r)."""
    def dynamics(x, r):
        f = ca.vertcat(0.9 * x[0] + 0.01 * r[0], 0.9 * x[1] + eval(f_extra))
        g = ca.vertcat(0, 1 + eval(g_extra))
        return f, g
    return Model(dynamics=dynamics, state_box=[[0.1, 1.1], [-0.1, 1.1]], input_box=[[-1, 1]],
                 parameter_box=[[1.15, 3.125], [1.275, 3.438]], dt=0.1, name="toy")


def _grid(model, count=3):
    from ccm_casadi.certificate import box_grid, grid_product
    return grid_product(box_grid(model.state_box, count), box_grid(model.input_box, count),
                        box_grid(model.parameter_box, count))


@pytest.mark.parametrize("f_extra, g_extra, names, x", [
    ("ca.if_else(x[0] > 1.05, ca.inf, 0)", "0", "f", [1.1, -0.1]),
    ("0", "ca.if_else(x[1] > 1.0, np.nan, 0)", "g and B = ∂x+/∂u", [0.1, 1.1]),
    ("ca.sqrt(ca.fabs(x[0] - 0.6))", "0", "A = ∂x+/∂x", [0.6, -0.1]),
])
def test_check_finite_names_the_first_non_finite_point(f_extra, g_extra, names, x):
    model = _plant(f_extra, g_extra)
    X, U, R = _grid(model)
    with pytest.raises(ModelError) as info:
        model.check_finite(X, U, R, where="the training grid")
    msg = str(info.value)
    assert f"{names} not finite at x = {x}" in msg, msg
    assert "of the training grid" in msg and "\n" not in msg
    _plant().check_finite(X, U, R)          # finite dynamics pass
    load_model(CSTR).check_finite(*_grid(load_model(CSTR), 5), chunk=100)


def test_sys_exit_in_a_model_file_is_a_model_error(tmp_path):
    path = tmp_path / "quits.py"
    path.write_text("import sys\nsys.exit(3)\n")
    with pytest.raises(ModelError, match=r"sys.exit\(3\)") as info:
        load_model(path)
    assert str(path) in str(info.value)


def _same_sizes_other_plant(model, gain=0.9):
    """A plant with ``model``'s boxes and sizes but other dynamics: x+ = gain x + 0.1 u."""
    return Model(lambda x, r: (gain * x, 0.1 * ca.DM.ones(model.n, model.m)), model.state_box,
                 model.input_box, model.parameter_box, model.dt, name="other")


def test_the_fingerprint_tells_plants_of_the_same_sizes_apart(cstr):
    points, successors = cstr.fingerprint()
    assert points.shape == (8, cstr.n + cstr.m + cstr.l) and successors.shape == (8, cstr.n)
    for i, (lo, hi) in enumerate(np.vstack([cstr.state_box, cstr.input_box,
                                            cstr.parameter_box])):
        assert np.all((points[:, i] >= lo) & (points[:, i] <= hi))
    again = load_model(CSTR).fingerprint()
    np.testing.assert_array_equal(again[0], points)  # deterministic, no random state
    np.testing.assert_array_equal(again[1], successors)
    assert cstr.fingerprint_mismatch(points, successors) == ""
    x, u, r = points[3, :2], points[3, 2:3], points[3, 3:]
    np.testing.assert_allclose(successors[3], np.array(cstr.step(x, u, r)).ravel(), rtol=1e-15)
    where = _same_sizes_other_plant(cstr).fingerprint_mismatch(points, successors)
    assert where.startswith("at x = ") and "the saved one" in where
    edited = successors.copy()
    edited[5, 1] *= 1 + 1e-5
    assert "the saved one" in cstr.fingerprint_mismatch(points, edited)
    assert "2 states" in cstr.fingerprint_mismatch(points[:, :4], successors)
    assert cstr.fingerprint_mismatch(points, np.full_like(successors, np.nan)) != ""


def test_the_fingerprint_of_a_plant_with_nan_matches_itself_and_empty_ones_do_not():
    """Found by a review: NaN = NaN was a mismatch, and no points crashed CasADi's map."""
    model = Model(lambda x, r: (ca.sqrt(x), ca.DM.ones(1, 1)), [[-1, 1]], [[-1, 1]], [[0, 1]],
                  1.0, name="sqrt")
    points, successors = model.fingerprint()
    assert np.any(np.isnan(successors)) and model.fingerprint_mismatch(points, successors) == ""
    assert "0 points" in model.fingerprint_mismatch(np.zeros((0, 3)), np.zeros((0, 1)))
