"""Tests of the one contraction-rate kernel (ccm_casadi.rates)."""

import numpy as np
import scipy.linalg

from ccm_casadi.rates import closed_loop_rates, point_rates


def _random_points(rng, N=40, n=3, m=2):
    G = rng.normal(size=(N, n, n))
    M0 = G @ np.swapaxes(G, 1, 2) + 0.5 * np.eye(n)
    H = rng.normal(size=(N, n, n))
    M1 = H @ np.swapaxes(H, 1, 2) + 0.5 * np.eye(n)
    return M0, M1, 0.5 * rng.normal(size=(N, n, n)), rng.normal(size=(N, n, m)), \
        0.3 * rng.normal(size=(N, m, n))


def test_rate_is_one_minus_the_generalised_eigenvalue():
    rng = np.random.default_rng(0)
    M0, M1, A, B, K = _random_points(rng)
    rates = point_rates(M0, M1, A, B, K)
    for i in range(len(rates)):
        Phi = A[i] + B[i] @ K[i]
        lam = scipy.linalg.eigh(Phi.T @ M1[i] @ Phi, M0[i], eigvals_only=True)[-1]
        assert abs(rates[i] - (1 - lam)) < 1e-10
        # the largest β with (1 − β) M0 − Φᵀ M1 Φ ⪰ 0: PSD at the rate, not just above it
        gap = (1 - rates[i]) * M0[i] - Phi.T @ M1[i] @ Phi
        assert np.linalg.eigvalsh(gap)[0] > -1e-9
        assert np.linalg.eigvalsh((1 - rates[i] + 1e-6) * M0[i] - Phi.T @ M1[i] @ Phi)[0] > 0
        assert np.linalg.eigvalsh((1 - rates[i] - 1e-6) * M0[i] - Phi.T @ M1[i] @ Phi)[0] < 0


def test_known_rate_of_a_scaled_identity():
    # Φ = a I, M0 = M1 = I: β = 1 − a²
    N, n = 5, 2
    eye = np.broadcast_to(np.eye(n), (N, n, n))
    a = np.linspace(0.1, 0.9, N)
    rates = closed_loop_rates(eye, eye, a[:, None, None] * eye)
    np.testing.assert_allclose(rates, 1 - a ** 2, rtol=0, atol=1e-14)


def test_a_bad_point_gets_minus_inf_alone():
    rng = np.random.default_rng(1)
    M0, M1, A, B, K = _random_points(rng, N=6)
    good = point_rates(M0, M1, A, B, K)
    M0, M1, A = M0.copy(), M1.copy(), A.copy()
    M0[1] = -np.eye(3)                  # M(x) not positive definite
    M1[3] = np.diag([1.0, 0.0, 1.0])    # M(x+) singular
    A[4, 0, 0] = np.nan                 # a NaN Jacobian
    rates = point_rates(M0, M1, A, B, K)
    assert np.all(np.isneginf(rates[[1, 3, 4]]))
    keep = [0, 2, 5]
    np.testing.assert_array_equal(rates[keep], good[keep])


def test_asymmetric_rounding_is_symmetrised_and_empty_batches_work():
    rng = np.random.default_rng(2)
    M0, M1, A, B, K = _random_points(rng, N=4)
    skew = 1e-13 * rng.normal(size=M0.shape)
    np.testing.assert_allclose(point_rates(M0 + skew, M1, A, B, K), point_rates(M0, M1, A, B, K),
                               rtol=0, atol=1e-11)
    assert point_rates(M0[:0], M1[:0], A[:0], B[:0], K[:0]).shape == (0,)
