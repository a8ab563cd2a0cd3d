"""Tests of the small Newton solvers (ccm_casadi.newton) against closed-form answers."""

import numpy as np

from ccm_casadi.newton import kkt_newton, projected_newton


def _quadratic(A, b):
    return lambda x: (0.5 * x @ A @ x - b @ x, A @ x - b, A)


def test_projected_newton_interior_and_active_bounds():
    A = np.array([[2.0, 0.5], [0.5, 1.0]])
    b = np.array([1.0, 0.2])
    free = projected_newton(_quadratic(A, b), [0.9, 0.9], [-5, -5], [5, 5])
    assert free.success and np.allclose(free.x, np.linalg.solve(A, b), atol=1e-14)
    boxed = projected_newton(_quadratic(A, b), [0.9, 0.9], [0.0, 0.3], [1.0, 1.0])
    # x2 held at its lower bound 0.3, x1 minimises with x2 fixed: 2 x1 + 0.15 = 1
    assert boxed.success and np.allclose(boxed.x, [0.425, 0.3], atol=1e-14)


def test_projected_newton_nonlinear_and_failures():
    def rosen(x):
        a, b = x
        f = (1 - a) ** 2 + 10 * (b - a * a) ** 2
        g = np.array([-2 * (1 - a) - 40 * a * (b - a * a), 20 * (b - a * a)])
        H = np.array([[2 - 40 * b + 120 * a * a, -40 * a], [-40 * a, 20.0]])
        return f, g, H
    res = projected_newton(rosen, [0.8, 0.6], [0, 0], [2, 2])
    assert res.success and np.allclose(res.x, [1.0, 1.0], atol=1e-12)
    saddle = projected_newton(_quadratic(np.diag([1.0, -1.0]), np.zeros(2)), [0.1, 0.1],
                              [-1, -1], [1, 1])
    assert not saddle.success and "positive definite" in saddle.status
    nan = projected_newton(lambda x: (np.nan, x, np.eye(2)), [0.1, 0.1], [-1, -1], [1, 1])
    assert not nan.success


def test_kkt_newton_equality_constrained_quadratic():
    # min x² + y² s.t. x + y = 1: (0.5, 0.5), multiplier -1
    def kkt(z, lam):
        return (float(z @ z), 2 * z, np.array([z.sum() - 1]), np.ones((1, 2)), 2 * np.eye(2))
    res = kkt_newton(kkt, [0.9, 0.3], [0.0], [-2, -2], [2, 2])
    assert res.success and np.allclose(res.x, [0.5, 0.5], atol=1e-15)
    assert np.allclose(res.multipliers, [-1.0])
    at_bound = kkt_newton(kkt, [0.9, 0.3], [0.0], [0.5, -2], [2, 2])
    assert not at_bound.success and "bound" in at_bound.status


def test_kkt_newton_refuses_a_maximum():
    # max of x² + y² on the line (a stationary point with negative reduced curvature)
    def kkt(z, lam):
        return (float(-z @ z), -2 * z, np.array([z.sum() - 1]), np.ones((1, 2)),
                -2 * np.eye(2))
    res = kkt_newton(kkt, [0.9, 0.3], [0.0], [-2, -2], [2, 2])
    assert not res.success and "reduced Hessian" in res.status
