"""Tests of scenario files (ccm_casadi.scenario): a valid file loads, a bad one is refused."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from ccm_casadi.errors import ScenarioError
from ccm_casadi.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]

VALID = """\
model = "cstr"

[plant]
parameter = [1.25, 1.375]

[estimator]
initial_estimate = [2.50, 1.522]
start_step = 2
horizon = 10

[simulation]
steps = 80
x0 = [0.6, 0.01]
setpoints = [{ step = 0, x = [0.936, 0.2] }, { step = 6, x = [0.940, 0.3] }]

[reference]
weights = [0.0, 1.0]

[design]
beta = 0.26
beta_relaxed = 0.21
hidden_layers = [15, 15, 15]
"""

SETPOINTS = "setpoints = [{ step = 0, x = [0.936, 0.2] }, { step = 6, x = [0.940, 0.3] }]"

WRONG_SHAPES = """\
import casadi as ca
from ccm_casadi.model import Model

def dynamics(x, r):
    return ca.vertcat(x[0], x[1], x[0]), ca.vertcat(0, 1)

model = Model(dynamics=dynamics, state_box=[[0.1, 1.1], [-0.1, 1.1]], input_box=[[-1, 1]],
              parameter_box=[[1.15, 3.125], [1.275, 3.438]], dt=0.1, name="wrong_shapes")
"""


@pytest.fixture
def folder(tmp_path):
    """A folder with a copy of the CSTR model beside the scenario files."""
    shutil.copy(ROOT / "problems" / "cstr.py", tmp_path / "cstr.py")
    return tmp_path


def write(folder, text, name="case.toml"):
    path = folder / name
    path.write_text(text, encoding="utf-8")
    return path


def edited(old, new):
    assert old in VALID, old
    return VALID.replace(old, new, 1)


def test_valid_file_loads(folder):
    path = write(folder, VALID, "example.toml")
    s = load_scenario(path)
    assert s.name == "example" and s.path == path
    assert s.model_path == (folder / "cstr.py").resolve()
    assert (s.model.n, s.model.m, s.model.l) == (2, 1, 2)
    np.testing.assert_array_equal(s.true_parameter, [1.25, 1.375])
    np.testing.assert_array_equal(s.initial_estimate, [2.50, 1.522])
    assert s.estimator_start == 2 and s.horizon == 10 and s.steps == 80
    np.testing.assert_array_equal(s.x0, [0.6, 0.01])
    assert [sp.step for sp in s.setpoints] == [0, 6]
    np.testing.assert_array_equal(s.setpoint_at(5), [0.936, 0.2])
    np.testing.assert_array_equal(s.setpoint_at(6), [0.940, 0.3])
    np.testing.assert_array_equal(s.reference_weights, [0.0, 1.0])
    assert s.beta == 0.26 and s.beta_relaxed == 0.21 and s.hidden_layers == [15, 15, 15]
    assert s.with_estimator_off().estimator_start is None


def test_estimator_can_be_switched_off_and_setpoints_are_sorted(folder):
    text = edited(SETPOINTS, "setpoints = [{ step = 6, x = [0.940, 0.3] }, "
                             "{ step = 0, x = [0.936, 0.2] }]")
    text = text.replace("start_step = 2", "start_step = false")
    assert "start_step = false" in text
    s = load_scenario(write(folder, text))
    assert s.estimator_start is None
    assert [sp.step for sp in s.setpoints] == [0, 6]


def refused(path, *fragments):
    """Load ``path``; the ScenarioError must name the file and every fragment."""
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert str(path) in message, message
    for fragment in fragments:
        assert fragment in message, message
    assert "\n" not in message.strip(), "one line"
    return message


CASES = {
    # name: (old text, new text, key the message must name)
    "unknown top-level key": ('model = "cstr"\n', 'model = "cstr"\ncolour = "blue"\n', "colour"),
    "unknown key in a section": ("horizon = 10\n", "horizon = 10\nhorizont = 12\n",
                                 "estimator.horizont"),
    "missing key": ("horizon = 10\n", "", "estimator.horizon"),
    "missing top-level key": ('model = "cstr"\n', "", "model"),
    "missing section": ("[plant]\nparameter = [1.25, 1.375]\n", "", "plant"),
    "string for a number": ("beta = 0.26", 'beta = "0.26"', "design.beta"),
    "float for an int": ("horizon = 10", "horizon = 10.0", "estimator.horizon"),
    "float for an int in a list": ("hidden_layers = [15, 15, 15]", "hidden_layers = [15, 15.5]",
                                   "design.hidden_layers"),
    "bool for a number": ("steps = 80", "steps = true", "simulation.steps"),
    "number for a list": ("parameter = [1.25, 1.375]", "parameter = 1.25", "plant.parameter"),
    "string for the model": ('model = "cstr"', "model = 3", "model"),
    "nan": ("beta = 0.26", "beta = nan", "design.beta"),
    "inf in a vector": ("parameter = [1.25, 1.375]", "parameter = [inf, 1.375]",
                        "plant.parameter"),
    "nan in the initial state": ("x0 = [0.6, 0.01]", "x0 = [nan, 0.01]", "simulation.x0"),
    "-inf in a setpoint": ("x = [0.940, 0.3]", "x = [0.940, -inf]", "simulation.setpoints[1].x"),
    "parameter outside the box": ("parameter = [1.25, 1.375]", "parameter = [1.0, 1.375]",
                                  "plant.parameter"),
    "parameter of the wrong dimension": ("parameter = [1.25, 1.375]",
                                         "parameter = [1.25, 1.375, 2.0]", "plant.parameter"),
    "initial estimate outside the box": ("initial_estimate = [2.50, 1.522]",
                                         "initial_estimate = [2.50, 3.5]",
                                         "estimator.initial_estimate"),
    "x0 outside the state box": ("x0 = [0.6, 0.01]", "x0 = [0.6, -0.2]", "simulation.x0"),
    "setpoint outside the state box": ("x = [0.940, 0.3]", "x = [0.940, 1.2]",
                                       "simulation.setpoints[1].x"),
    "setpoints without step 0": ("{ step = 0, x = [0.936, 0.2] }",
                                 "{ step = 1, x = [0.936, 0.2] }", "simulation.setpoints"),
    "setpoint with an extra key": ("{ step = 6, x = [0.940, 0.3] }",
                                   "{ step = 6, x = [0.940, 0.3], y = 1 }",
                                   "simulation.setpoints[1]"),
    "negative horizon": ("horizon = 10", "horizon = -1", "estimator.horizon"),
    "beta outside (0, 1)": ("beta = 0.26", "beta = 1.5", "design.beta"),
    "model file that does not exist": ('model = "cstr"', 'model = "no_such_plant"', "model"),
    "arrival cost that is not a bool": ("horizon = 10\n", "horizon = 10\narrival_cost = 1\n",
                                        "estimator.arrival_cost"),
    "arrival cost with the prediction-error form": (
        "horizon = 10\n", "horizon = 10\narrival_cost = true\n", "estimator.arrival_cost"),
    "negative noise realisations": (
        "hidden_layers = [15, 15, 15]\n", "hidden_layers = [15, 15, 15]\n[noise]\n"
        "measurement_std = [0.01, 0.012]\nrealisations = -1\n", "noise.realisations"),
    "negative diagonal floor": (
        "hidden_layers = [15, 15, 15]\n", "hidden_layers = [15, 15, 15]\n[training]\n"
        "diagonal_floor = -0.1\n", "training.diagonal_floor"),
    "zero diagonal weight": (
        "hidden_layers = [15, 15, 15]\n", "hidden_layers = [15, 15, 15]\n[training]\n"
        "diagonal_weight = 0.0\n", "training.diagonal_weight"),
    "negative weight decay": (
        "hidden_layers = [15, 15, 15]\n", "hidden_layers = [15, 15, 15]\n[training]\n"
        "weight_decay = -1e-5\n", "training.weight_decay"),
    "negative verifier budget": (
        "hidden_layers = [15, 15, 15]\n", "hidden_layers = [15, 15, 15]\n[training]\n"
        "verifier_boxes = -1\n", "training.verifier_boxes"),
    "screen switch that is not a boolean": (
        "hidden_layers = [15, 15, 15]\n", "hidden_layers = [15, 15, 15]\n[training]\n"
        "screen_check = 0\n", "training.screen_check"),
    # found by a user-facing review: accepted, then a traceback or a wrong report
    "setpoint after the last step": ("{ step = 6, x = [0.940, 0.3] }",
                                     "{ step = 500, x = [0.940, 0.3] }",
                                     "simulation.setpoints[1].step"),
    "steps beyond the limit": ("steps = 80", "steps = 10000000000", "simulation.steps"),
    "estimator starting after the last step": ("start_step = 2", "start_step = 999",
                                               "estimator.start_step"),
    "horizon longer than the run": ("horizon = 10", "horizon = 5000", "estimator.horizon"),
    "negative paper steps": ("steps = 80\n", "steps = 80\npaper_steps = -3\n",
                             "simulation.paper_steps"),
    "paper steps beyond the run": ("steps = 80\n", "steps = 80\npaper_steps = 500\n",
                                   "simulation.paper_steps"),
    "a training grid that cannot fit in memory": (
        "hidden_layers = [15, 15, 15]\n", "hidden_layers = [15, 15, 15]\n[training]\n"
        "x_count = 100000\n", "training.x_count"),
    "a robust grid that cannot fit in memory": (
        "hidden_layers = [15, 15, 15]\n", "hidden_layers = [15, 15, 15]\n[training]\n"
        "robust_r_count = 100\n", "training.robust_r_count"),
    "noise realisations without noise": (
        "hidden_layers = [15, 15, 15]\n", "hidden_layers = [15, 15, 15]\n[noise]\n"
        "measurement_std = [0.0, 0.0]\nrealisations = 3\n", "noise.realisations"),
}


def test_a_zero_diagonal_floor_switches_the_hinge_off(folder):
    path = write(folder, edited("hidden_layers = [15, 15, 15]\n",
                                "hidden_layers = [15, 15, 15]\n[training]\ndiagonal_floor = 0.0\n"))
    assert load_scenario(path).training == {"diagonal_floor": 0.0}


def test_weight_decay_is_a_training_setting(folder):
    path = write(folder, edited("hidden_layers = [15, 15, 15]\n",
                                "hidden_layers = [15, 15, 15]\n[training]\nweight_decay = 3e-5\n"))
    assert load_scenario(path).training == {"weight_decay": 3e-5}
    path = write(folder, edited("hidden_layers = [15, 15, 15]\n",
                                "hidden_layers = [15, 15, 15]\n[training]\nweight_decay = 0.0\n"))
    assert load_scenario(path).training == {"weight_decay": 0.0}


def test_a_zero_verifier_budget_switches_the_verifier_off(folder):
    path = write(folder, edited("hidden_layers = [15, 15, 15]\n",
                                "hidden_layers = [15, 15, 15]\n[training]\nverifier_boxes = 0\n"))
    assert load_scenario(path).training == {"verifier_boxes": 0}


def test_the_check_screen_can_be_switched_off(folder):
    path = write(folder, edited("hidden_layers = [15, 15, 15]\n",
                                "hidden_layers = [15, 15, 15]\n[training]\nscreen_check = false\n"))
    assert load_scenario(path).training == {"screen_check": False}


@pytest.mark.parametrize("old, new, key", CASES.values(), ids=list(CASES))
def test_bad_value_is_refused_with_the_key_named(folder, old, new, key):
    refused(write(folder, edited(old, new)), f"'{key}'")


def test_malformed_toml_is_refused(folder):
    message = refused(write(folder, edited("horizon = 10", "horizon = = 10")), "TOML")
    assert "line 9" in message


def test_missing_scenario_file_is_refused(folder):
    refused(folder / "nothing_here.toml", "does not exist")


def test_model_with_wrong_shapes_is_refused(folder):
    (folder / "wrong_shapes.py").write_text(WRONG_SHAPES)
    refused(write(folder, edited('model = "cstr"', 'model = "wrong_shapes"')), "'model'",
            "shape (3, 1)")


def test_model_file_without_model_is_refused(folder):
    (folder / "empty.py").write_text("plant = None\n")
    refused(write(folder, edited('model = "cstr"', 'model = "empty"')), "'model'")


def test_setpoint_errors_name_the_entry_as_written(folder):
    """The index in the key is the entry's position in the file, not in step order."""
    text = edited(SETPOINTS, "setpoints = [{ step = 6, x = [0.940, 1.2] }, "
                             "{ step = 0, x = [0.936, 0.2] }]")
    refused(write(folder, text), "'simulation.setpoints[0].x'")


def test_setpoint_of_the_wrong_dimension_is_refused(folder):
    refused(write(folder, edited("x = [0.940, 0.3]", "x = [0.940]")),
            "'simulation.setpoints[1].x'", "2 numbers")


@pytest.mark.parametrize("name", ["../cstr", "sub/cstr", "/abs/evil", "..", ".hidden",
                                  "a\\\\b", ""])
def test_model_must_be_a_plain_name_beside_the_scenario(folder, name):
    """A scenario runs only the model file next to it: no folders, no '..', no absolute path."""
    scen = folder / "scen"
    (scen / "sub").mkdir(parents=True)
    shutil.copy(folder / "cstr.py", scen / "sub" / "cstr.py")   # both exist: refused by name
    evil = folder / "evil.py"
    evil.write_text("raise SystemExit('ran a file outside the scenario folder')\n")
    if name == "/abs/evil":
        name = str(evil.with_suffix(""))
    refused(write(scen, VALID.replace('model = "cstr"', f'model = "{name}"', 1)), "'model'",
            "plain name")
