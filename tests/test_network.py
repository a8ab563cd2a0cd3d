"""Tests of the metric network (ccm_casadi.network): CasADi and NumPy agree, M ≻ m_floor I."""

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from ccm_casadi.certificate import casadi_metric_batch
from ccm_casadi.errors import ConfigError
from ccm_casadi.model import load_model
from ccm_casadi.network import MetricNetwork

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cstr():
    return load_model(ROOT / "problems" / "cstr.py")


def networks(cstr):
    """The CSTR's network and a 3-state, 2-input one (L and K not square, not symmetric)."""
    yield MetricNetwork.for_model(cstr, hidden_layers=(6, 5))
    yield MetricNetwork(n=3, m=2, l=1, x_box=np.array([[-1.0, 1.0], [0.0, 2.0], [-5.0, 5.0]]),
                        r_box=np.array([[1.0, 3.0]]), hidden_layers=[4, 7, 3], m_floor=0.2)


def random_inputs(net, N, rng, spread=1.0):
    """Points of the boxes, scaled about their centres by ``spread``."""
    def draw(box, k):
        centre, half = box.mean(axis=1), 0.5 * (box[:, 1] - box[:, 0])
        return centre + spread * half * rng.uniform(-1.0, 1.0, (k, box.shape[0]))
    return draw(net.x_box, N), draw(net.r_box, N)


def test_sizes_and_weight_count(cstr):
    net = MetricNetwork.for_model(cstr)
    assert net.hidden_layers == [15, 15, 15]
    # inputs (x, r); outputs the 3 entries of L and the 2 of K
    assert net.sizes == [4, 15, 15, 15, 5]
    assert net.n_weights == (4 * 15 + 15) + 2 * (15 * 15 + 15) + (15 * 5 + 5)
    assert net.initial_weights(0).shape == (net.n_weights,)


def test_numpy_batch_equals_casadi_function(cstr):
    rng = np.random.default_rng(0)
    for net in networks(cstr):
        for _ in range(3):
            theta = rng.normal(0.0, 1.0, net.n_weights)
            X, R = random_inputs(net, 40, rng, spread=1.5)
            M, K = net.batch(theta)(X, R)
            fn = net.casadi_function(theta)
            assert fn.name_in() == ["x", "r"] and fn.name_out() == ["M", "K"]
            assert M.shape == (40, net.n, net.n) and K.shape == (40, net.m, net.n)
            for i in range(X.shape[0]):
                Mi, Ki = fn(X[i], R[i])
                np.testing.assert_allclose(M[i], np.array(Mi), rtol=0, atol=1e-12)
                np.testing.assert_allclose(K[i], np.array(Ki), rtol=0, atol=1e-12)
            # the certificate's mapped evaluator of the Function agrees too
            M2, K2 = casadi_metric_batch(fn)(X, R)
            np.testing.assert_allclose(M2, M, rtol=0, atol=1e-12)
            np.testing.assert_allclose(K2, K, rtol=0, atol=1e-12)


def test_float32_batch_is_the_network_to_float32_rounding(cstr):
    rng = np.random.default_rng(2)
    for net in networks(cstr):
        theta = rng.normal(0.0, 1.0, net.n_weights)
        X, R = random_inputs(net, 200, rng, spread=1.5)
        M, K = net.batch(theta)(X, R)
        M32, K32 = net.batch(theta, np.float32)(X, R)
        assert M32.dtype == K32.dtype == np.float64
        scale = max(np.abs(M).max(), np.abs(K).max())
        assert 0 < np.abs(M32 - M).max() < 1e-5 * scale
        assert np.abs(K32 - K).max() < 1e-5 * scale


def test_symbolic_in_mx_equals_the_function(cstr):
    """The training graph (MX weights) is the same network as the saved Function."""
    net = MetricNetwork.for_model(cstr, hidden_layers=(6, 5))
    theta = np.random.default_rng(1).normal(0.0, 1.0, net.n_weights)
    th, x, r = ca.MX.sym("theta", net.n_weights), ca.MX.sym("x", 2), ca.MX.sym("r", 2)
    M, K = net.symbolic(th, x, r)
    fn = ca.Function("f", [th, x, r], [M, K])
    Mf, Kf = net.casadi_function(theta)([0.3, 0.7], [2.0, 2.0])
    Mm, Km = fn(theta, [0.3, 0.7], [2.0, 2.0])
    np.testing.assert_allclose(np.array(Mm), np.array(Mf), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array(Km), np.array(Kf), rtol=0, atol=1e-12)


@pytest.mark.parametrize("spread", [1.0, 10.0, 1e4])
def test_metric_is_positive_definite_with_the_floor(cstr, spread):
    rng = np.random.default_rng(2)
    for net in networks(cstr):
        for scale in (0.1, 1.0, 5.0):
            theta = rng.normal(0.0, scale, net.n_weights)
            X, R = random_inputs(net, 2000, rng, spread=spread)
            M, _ = net.batch(theta)(X, R)
            assert np.all(np.isfinite(M))
            np.testing.assert_array_equal(M, np.swapaxes(M, 1, 2))
            lam = np.linalg.eigvalsh(M)
            assert lam[:, 0].min() >= net.m_floor * (1 - 1e-9)
            # bounded by construction: tanh hidden layers bound L whatever the input
            assert lam[:, -1].max() < 1e6


def test_initial_weights_are_seeded_and_start_near_identity(cstr):
    net = MetricNetwork.for_model(cstr)
    a, b, c = net.initial_weights(3), net.initial_weights(3), net.initial_weights(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    X, R = random_inputs(net, 100, np.random.default_rng(0))
    M, K = net.batch(a)(X, R)
    # L = I plus a small perturbation: M near (1 + m_floor) I, K near 0
    np.testing.assert_allclose(M, np.broadcast_to((1 + net.m_floor) * np.eye(2), M.shape),
                               atol=0.5)
    assert np.abs(K).max() < 0.5


def test_saved_function_loads_with_the_same_values(cstr, tmp_path):
    rng = np.random.default_rng(5)
    for k, net in enumerate(networks(cstr)):
        theta = rng.normal(0.0, 1.0, net.n_weights)
        fn = net.casadi_function(theta)
        path = tmp_path / f"metric{k}.casadi"
        fn.save(str(path))
        loaded = ca.Function.load(str(path))
        assert loaded.name_in() == ["x", "r"] and loaded.name_out() == ["M", "K"]
        assert loaded.size_out(0) == (net.n, net.n) and loaded.size_out(1) == (net.m, net.n)
        X, R = random_inputs(net, 20, rng, spread=2.0)
        for i in range(X.shape[0]):
            for a, b in zip(fn(X[i], R[i]), loaded(X[i], R[i]), strict=True):
                np.testing.assert_array_equal(np.array(a), np.array(b))


@pytest.mark.parametrize("widths", [[0], [], ["abc"], [2.5], [-1], [True], ["15"], "15", b"15", 15])
def test_hidden_layers_that_are_not_positive_widths_are_refused(cstr, widths):
    """Found by a review: a zero-width network was trained and reported."""
    with pytest.raises(ConfigError, match="hidden_layers"):
        MetricNetwork.for_model(cstr, widths)


def test_m_floor_must_not_be_negative(cstr):
    for floor in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="m_floor"):
            MetricNetwork.for_model(cstr, (4,), floor)
