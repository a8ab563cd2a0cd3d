"""Small plants with known contraction rates, shared by the verifier and falsifier tests."""

import casadi as ca

from ccm_casadi.model import Model


def face_problem():
    """``x+ = x + u`` on ``X = [0, 1]`` with ``M(x) = 1 + x`` and ``K = −0.5``.

    The rate is ``1 − 0.25 (1 + x+)/(1 + x)``, whose minimum over the domain
    (``x+ ∈ X``) is 0.5 at ``x = 0``, ``x+ = 1`` (the corner ``x = 0``, ``u = 1``
    of the box); without the face it would be 0.25.
    """
    def dynamics(x, r):
        return x + 0 * r, ca.DM([[1.0]])
    model = Model(dynamics=dynamics, state_box=[[0, 1]], input_box=[[-1, 1]],
                  parameter_box=[[0, 1]], dt=1.0, name="face")
    x, r = ca.SX.sym("x", 1), ca.SX.sym("r", 1)
    metric = ca.Function("metric", [x, r], [1 + x, ca.DM([[-0.5]])], ["x", "r"], ["M", "K"])
    return model, metric
