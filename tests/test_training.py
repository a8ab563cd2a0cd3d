"""Tests of the offline training (ccm_casadi.training) on a small CSTR problem."""

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from ccm_casadi.certificate import (
    certify,
    contraction_rates,
    heldout_axis,
    linearise_batch,
    successor_inside,
)
from ccm_casadi.model import load_model
from ccm_casadi.network import MetricNetwork
from ccm_casadi.training import TrainingSettings, grid_data, points_data, train

ROOT = Path(__file__).resolve().parents[1]

# a coarse grid and a modest rate: a constant metric reaches about 0.21 on this box,
# so a small network can be certified at 0.15 within a few rounds
SETTINGS = TrainingSettings(beta=0.15, beta_margin=0.01, x_count=4, u_count=2, r_count=2,
                            rounds=6, max_iter=60, check_points=10_000, add_per_round=300,
                            seed=3)
HIDDEN = (8, 8)


@pytest.fixture(scope="module")
def cstr():
    return load_model(ROOT / "problems" / "cstr.py")


@pytest.fixture(scope="module")
def network(cstr):
    return MetricNetwork.for_model(cstr, hidden_layers=HIDDEN)


@pytest.fixture(scope="module")
def trained(cstr, network):
    lines, checkpoints = [], []
    result = train(cstr, network, SETTINGS, progress=lines.append,
                   checkpoint=lambda w, rounds: checkpoints.append((w.copy(), len(rounds))))
    return result, lines, checkpoints


def test_small_training_reaches_zero_loss(cstr, trained):
    result, lines, checkpoints = trained
    last = result.rounds[-1]
    assert result.converged, [(r.loss, r.violations) for r in result.rounds]
    assert len(result.rounds) <= SETTINGS.rounds
    assert last.fraction_satisfied == 1.0 and last.loss <= 1e-20
    assert last.violations == 0 and last.worst_check_rate > 0
    assert result.points == last.points >= len(grid_data(cstr, SETTINGS)[0])
    # every point of the initial grid satisfies the condition at the training rate
    data, _ = grid_data(cstr, SETTINGS)
    rates = contraction_rates(MetricNetwork.for_model(cstr, HIDDEN).batch(result.weights), cstr,
                              data.x, data.u, data.r_plant, data.r_metric)
    assert rates.min() >= SETTINGS.beta + SETTINGS.beta_margin - 1e-9
    # progress after every round and a checkpoint of the weights after every round
    assert sum(line.startswith("round ") for line in lines) == len(result.rounds)
    assert [k for _, k in checkpoints] == list(range(1, len(result.rounds) + 1))
    np.testing.assert_array_equal(checkpoints[-1][0], result.weights)


def test_certificate_holds_on_points_training_never_saw(cstr, network, trained):
    result, _, _ = trained
    batch = network.batch(result.weights)
    rng = np.random.default_rng(12345)  # not the training seed
    N = 20_000
    X = rng.uniform(cstr.state_box[:, 0], cstr.state_box[:, 1], (N, cstr.n))
    U = rng.uniform(cstr.input_box[:, 0], cstr.input_box[:, 1], (N, cstr.m))
    R = rng.uniform(cstr.parameter_box[:, 0], cstr.parameter_box[:, 1], (N, cstr.l))
    inside = successor_inside(cstr, X, U, R)  # the problem training solves
    assert inside.mean() > 0.5
    rates = contraction_rates(batch, cstr, X[inside], U[inside], R[inside])
    assert np.all(rates > SETTINGS.beta), f"{np.sum(rates <= SETTINGS.beta)} fresh points fail"
    # and on a held-out grid three times denser than the training grid
    s = SETTINGS
    cert = certify(batch, cstr, s.beta, heldout_axis(s.x_count), heldout_axis(s.u_count),
                   heldout_axis(s.r_count))
    assert cert.fraction == 1.0 and cert.worst_rate > s.beta


def test_same_seed_gives_the_same_weights(cstr, network, trained):
    result, _, _ = trained
    again = train(cstr, network, SETTINGS)
    np.testing.assert_array_equal(again.weights, result.weights)
    assert [r.points for r in again.rounds] == [r.points for r in result.rounds]


def test_resuming_from_trained_weights_needs_no_work(cstr, network, trained):
    result, _, _ = trained
    resumed = train(cstr, network, SETTINGS, initial_weights=result.weights)
    assert resumed.converged and len(resumed.rounds) == 1
    assert resumed.rounds[0].iterations == 0
    np.testing.assert_array_equal(resumed.weights, result.weights)


def test_points_data_drops_transitions_leaving_the_box(cstr):
    rng = np.random.default_rng(0)
    N = 500
    X = rng.uniform(cstr.state_box[:, 0], cstr.state_box[:, 1], (N, 2))
    U = rng.uniform(-1.0, 1.0, (N, 1))
    R = rng.uniform(cstr.parameter_box[:, 0], cstr.parameter_box[:, 1], (N, 2))
    R_hat = rng.uniform(cstr.parameter_box[:, 0], cstr.parameter_box[:, 1], (N, 2))
    data, dropped = points_data(cstr, X, U, R, R_hat, 0.2)
    xn, A, B = linearise_batch(cstr, X, U, R)
    box = cstr.state_box
    keep = np.all((xn >= box[:, 0]) & (xn <= box[:, 1]), axis=1)
    assert 0 < dropped == int((~keep).sum()) < N
    assert len(data) == N - dropped
    np.testing.assert_array_equal(data.x, X[keep])
    np.testing.assert_array_equal(data.u, U[keep])
    np.testing.assert_array_equal(data.x_next, xn[keep])
    np.testing.assert_array_equal(data.A, A[keep])
    np.testing.assert_array_equal(data.B, B[keep])
    np.testing.assert_array_equal(data.r_plant, R[keep])
    np.testing.assert_array_equal(data.r_metric, R_hat[keep])
    np.testing.assert_array_equal(data.beta, 0.2)
    assert np.all((data.x_next >= box[:, 0]) & (data.x_next <= box[:, 1]))
    # a hot reactor heated further leaves the box: x2 = 1.1, u = 1
    hot, dropped = points_data(cstr, np.array([[0.5, 1.1]]), np.array([[1.0]]),
                               np.array([[1.25, 1.375]]), np.array([[1.25, 1.375]]), 0.2)
    assert dropped == 1 and len(hot) == 0


def test_grid_data_with_robust_pairs(cstr):
    s = replace(SETTINGS, beta_relaxed=0.1, robust_r_count=2, robust_x_count=3)
    data, dropped = grid_data(cstr, s)
    nominal = data.beta == s.beta + s.beta_margin
    robust = data.beta == s.beta_relaxed + s.beta_margin
    assert np.all(nominal | robust) and nominal.any() and robust.any()
    # nominal points: r̂ = r on the grid; robust points: every ordered pair with r̂ ≠ r
    np.testing.assert_array_equal(data.r_metric[nominal], data.r_plant[nominal])
    assert np.all(np.any(data.r_metric[robust] != data.r_plant[robust], axis=1))
    pairs = {(tuple(a), tuple(b))
             for a, b in zip(data.r_metric[robust], data.r_plant[robust], strict=True)}
    assert len(pairs) == 4 * 3
    total = 4 ** 2 * 2 * 2 ** 2 + len(pairs) * 3 ** 2 * 2
    assert len(data) + dropped == total
    packed = data.packed()
    assert packed.shape == (2 + 2 + 4 + 2 + 2 + 1, len(data))
    # CasADi's column-major vec of A in rows 4..7
    np.testing.assert_array_equal(packed[4:8, 0], data.A[0].T.reshape(-1))
