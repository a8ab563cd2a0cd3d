"""Tests of ccm_casadi.pair.TrainedPair: the committed pair loads; save and load round-trip."""

import shutil
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from ccm_casadi import storage
from ccm_casadi.errors import CacheError
from ccm_casadi.model import Model, load_model
from ccm_casadi.network import MetricNetwork
from ccm_casadi.pair import TrainedPair, plant_arrays

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "reports" / "paper_example"


@pytest.fixture(scope="module")
def cstr():
    return load_model(ROOT / "problems" / "cstr.py")


@pytest.fixture(scope="module")
def pair(cstr):
    return TrainedPair.load(PAPER, cstr)


def test_the_committed_pair_loads_and_matches_its_metric_file(pair):
    saved = np.load(PAPER / "weights.npz")
    assert pair.key == str(saved["key"])
    assert pair.weights_sha256 == str(saved["weights_sha256"])
    assert pair.network.sizes == [4, 15, 15, 15, 5]
    assert pair.training_log is not None and "rounds" in pair.training_log
    assert isinstance(pair.certificate, dict) and "entries" in pair.certificate
    mine, theirs = pair.metric_function(), ca.Function.load(str(PAPER / "metric.casadi"))
    for x, r in (([0.9, 0.3], [1.3, 1.4]), ([0.5, 0.1], [2.0, 1.2])):
        for a, b in zip(mine(x, r), theirs(x, r), strict=True):
            np.testing.assert_allclose(np.array(a), np.array(b), rtol=0, atol=1e-14)


def test_save_then_load_round_trips_without_the_model(pair, tmp_path):
    folder = pair.save(tmp_path / "new")
    assert sorted(p.name for p in folder.iterdir()) == [
        "metric.casadi", "training_log.json", "verification.json", "weights.npz"]
    again = TrainedPair.load(folder)  # the boxes are saved with the weights
    np.testing.assert_array_equal(again.weights, pair.weights)
    assert (again.key, again.weights_sha256) == (pair.key, pair.weights_sha256)
    assert again.network.sizes == pair.network.sizes and again.network.m == 1
    np.testing.assert_array_equal(again.network.x_box, pair.network.x_box)
    assert again.certificate == pair.certificate
    assert not [p for p in folder.iterdir() if p.name.startswith(".")]  # no temporaries left
    loaded = ca.Function.load(str(folder / "metric.casadi"))
    np.testing.assert_array_equal(np.array(loaded([0.9, 0.3], [1.3, 1.4])[0]),
                                  np.array(pair.metric_function()([0.9, 0.3], [1.3, 1.4])[0]))


def test_a_pair_without_optional_files(cstr, tmp_path):
    network = MetricNetwork.for_model(cstr, (4,))
    bare = TrainedPair(network, network.initial_weights(0), key="by hand")
    assert bare.certificate is None and bare.training_log is None
    bare.save(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metric.casadi", "weights.npz"]
    assert TrainedPair.load(tmp_path, cstr).certificate is None


def test_edited_or_foreign_weights_are_refused(pair, cstr, tmp_path):
    folder = tmp_path / "copy"
    shutil.copytree(PAPER, folder, ignore=shutil.ignore_patterns("*.png", "c"))
    z = storage.read_npz(folder / "weights.npz")
    z["weights"] = z["weights"] + 1e-9
    storage.write_npz(folder / "weights.npz", **z)
    with pytest.raises(CacheError, match="SHA-256"):
        TrainedPair.load(folder, cstr)
    with pytest.raises(CacheError, match="no normalisation boxes"):
        TrainedPair.load(PAPER)  # run's weights.npz has no boxes: the model is needed
    with pytest.raises(CacheError, match="weights"):
        TrainedPair(pair.network, pair.weights[:-1], key="k")
    with pytest.raises(CacheError, match="finite"):
        TrainedPair(pair.network, np.full_like(pair.weights, np.nan), key="k")
    other = MetricNetwork.for_model(cstr, (4,))
    TrainedPair(other, other.initial_weights(1), key="k").save(tmp_path / "small")
    grown = load_model(ROOT / "problems" / "cstr.py")
    assert TrainedPair.load(tmp_path / "small", grown).network.sizes == other.sizes


def test_a_pair_is_refused_for_another_plant_of_the_same_sizes(cstr, tmp_path):
    """Found by a review: a pair loaded, and exported, for any plant of the same sizes."""
    network = MetricNetwork.for_model(cstr, (4,))
    pair = TrainedPair(network, network.initial_weights(0), key="k")
    pair.save(tmp_path / "with", cstr)
    assert TrainedPair.load(tmp_path / "with", cstr).key == "k"
    other = Model(lambda x, r: (0.9 * x, 0.1 * ca.DM.ones(2, 1)), cstr.state_box,
                  cstr.input_box, cstr.parameter_box, cstr.dt, name="other")
    with pytest.raises(CacheError, match="another plant than model 'other': at x = "):
        TrainedPair.load(tmp_path / "with", other)
    wider = Model(cstr.dynamics, cstr.state_box + [[-0.1, 0.1], [0, 0]], cstr.input_box,
                  cstr.parameter_box, cstr.dt, name="wider")
    with pytest.raises(CacheError, match="box x_box"):
        TrainedPair.load(tmp_path / "with", wider)
    # a run's folder has no x_box / r_box: the saved points carry the boxes (found by a review)
    run_style = tmp_path / "run"
    run_style.mkdir()
    storage.write_npz(run_style / "weights.npz", weights=pair.weights, key=np.array("k"),
                      weights_sha256=np.array(pair.weights_sha256),
                      sizes=np.array(network.sizes), m_floor=np.array(network.m_floor),
                      **plant_arrays(cstr))
    assert TrainedPair.load(run_style, cstr).key == "k"
    for box in ("state_box", "input_box", "parameter_box"):
        edited = {"state_box": cstr.state_box, "input_box": cstr.input_box,
                  "parameter_box": cstr.parameter_box}
        edited[box] = edited[box] + 0.05
        moved = Model(cstr.dynamics, edited["state_box"], edited["input_box"],
                      edited["parameter_box"], cstr.dt, name="moved")
        with pytest.raises(CacheError, match="not those of this plant's boxes"):
            TrainedPair.load(run_style, moved)
    pair.save(tmp_path / "without")  # saved without the model: only sizes and boxes checked
    assert TrainedPair.load(tmp_path / "without", other).key == "k"
    z = storage.read_npz(tmp_path / "with" / "weights.npz")
    z["plant_points"] = np.array(["x"] * 8)
    storage.write_npz(tmp_path / "with" / "weights.npz", **z)
    with pytest.raises(CacheError, match="must be numbers"):
        TrainedPair.load(tmp_path / "with", cstr)

