"""The closed-form positivity test of 2×2 affine matrix families and the bisection it drives."""

import numpy as np
import pytest

from ccm_casadi.verify import _family_positive, _pair_positive, _PairPencil, _rate_bound


def _family(rng, B, k, centre, spread, err):
    """Random symmetric 2×2 affine families ``centre + Σ ε_i G_i ± E`` (shapes (B, 2, 2, ...))."""
    G = rng.normal(size=(B, 2, 2, k)) * spread
    G = 0.5 * (G + np.swapaxes(G, 1, 2))
    E = np.full((B, 2, 2), err)
    return np.broadcast_to(centre, (B, 2, 2)).copy(), G, E


def _members(rng, C, G, E, eps):
    """Members of each family at the noise values ``eps`` (shared by families), errors random."""
    eta = rng.uniform(-1.0, 1.0, size=eps.shape[:2] + (2, 2))
    eta = 0.5 * (eta + np.swapaxes(eta, 2, 3))
    return C + np.sum(eps * G, axis=-1) + eta * E


def _zero_family(B, k):
    return np.zeros((B, 2, 2)), np.zeros((B, 2, 2, k)), np.zeros((B, 2, 2))


def test_known_answers_of_the_pair_test():
    # t I − diag(0.5, 0.8) ± 0.01 entrywise: positive definite exactly for t > 0.81 (up to
    # the second-order Schur term 0.01²/(t − 0.51))
    B, k = 3, 1
    N = (np.broadcast_to(np.eye(2), (B, 2, 2)).copy(), np.zeros((B, 2, 2, k)),
         np.zeros((B, 2, 2)))
    C = (np.broadcast_to(np.diag([0.5, 0.8]), (B, 2, 2)).copy(), np.zeros((B, 2, 2, k)),
         np.full((B, 2, 2), 0.01))
    t = np.array([0.80, 0.8099, 0.8105])
    proved = _pair_positive(t, _PairPencil(*N, *C))
    assert proved.tolist() == [False, False, True]


def test_a_family_with_an_indefinite_member_is_never_proved():
    rng = np.random.default_rng(3)
    B, k = 400, 6
    C, G, E = _family(rng, B, k, np.diag([1.0, 0.05]), 0.02, 1e-3)
    members = _members(rng, C, G, E, rng.choice([-1.0, 1.0], size=(64, B, 1, 1, k)))
    indefinite = np.any(np.linalg.eigvalsh(members)[..., 0] <= 0, axis=0)
    assert indefinite.any()
    zero = _zero_family(B, k)
    proved = _pair_positive(np.zeros(B), _PairPencil(*zero, -C, -G, E))   # 0·N − (−C) = C
    assert not np.any(proved & indefinite)


def test_pair_test_is_sound_on_random_families():
    rng = np.random.default_rng(4)
    B, k = 300, 5
    N = _family(rng, B, k, np.eye(2), 0.01, 1e-4)
    C = _family(rng, B, k, np.diag([0.3, 0.7]), 0.01, 1e-4)
    t = rng.uniform(0.6, 0.9, B)
    proved = _pair_positive(t, _PairPencil(*N, *C))
    assert proved.any() and not proved.all()
    eps = rng.choice([-1.0, 1.0], size=(128, B, 1, 1, k))     # the symbols N and C share
    members = t[None, :, None, None] * _members(rng, *N, eps) - _members(rng, *C, eps)
    assert np.all(np.linalg.eigvalsh(members[:, proved])[..., 0] > 0)


def test_pair_test_proves_what_the_affine_ldl_proves():
    # near-diagonal families (as after the verifier's congruence): the closed form loses
    # nothing against the LDLᵀ in affine arithmetic
    rng = np.random.default_rng(5)
    B, k = 500, 8
    N = _family(rng, B, k, np.eye(2), 0.005, 1e-6)
    C = _family(rng, B, k, np.diag([0.2, 0.7]), 0.005, 1e-6)
    t = rng.uniform(0.7, 0.8, B)
    ldl = _family_positive(t, *N, *C)
    pair = _pair_positive(t, _PairPencil(*N, *C))
    assert ldl.any()
    assert np.all(pair[ldl])


def test_nan_entries_prove_nothing():
    B, k = 2, 1
    N = (np.broadcast_to(np.eye(2), (B, 2, 2)).copy(), np.zeros((B, 2, 2, k)),
         np.zeros((B, 2, 2)))
    C = (np.zeros((B, 2, 2)), np.zeros((B, 2, 2, k)), np.zeros((B, 2, 2)))
    C[1][1, 0, 0] = np.nan
    N[0][0, 1, 0] = np.nan
    assert not np.any(_pair_positive(np.ones(B), _PairPencil(*N, *C)))


@pytest.mark.parametrize("lam", [0.25, 0.6, 0.93])
def test_bisection_finds_the_generalised_eigenvalue_of_point_matrices(lam):
    # point families (no spread): the proved rate is 1 − λ_max(S, M) within the bracket's
    # resolution, and never above it
    from ccm_casadi.affine import Affine

    M = np.array([[2.0, 0.4], [0.4, 1.0]])
    Lc = np.linalg.cholesky(M)
    S = Lc @ np.diag([0.1, lam]) @ Lc.T
    B, k = 1, 2

    def forms(A):
        return [[Affine(np.full(B, A[i, j]), np.zeros((B, k)), np.zeros(B)) for j in range(2)]
                for i in range(2)]
    lb, _, _ = _rate_bound(forms(M), forms(S), None, B, k, structural=True)
    assert lb[0] <= 1 - lam
    assert lb[0] >= 1 - lam - 1e-4
