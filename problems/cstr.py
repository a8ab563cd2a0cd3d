"""The CSTR of the paper's Section 5, discretised with 0.1 h steps.

x1 is the normalised reactant concentration, x2 the reactor temperature and u
the jacket temperature; the uncertain parameters are the Damköhler numbers
r = (Da1, Da2).
"""

import casadi as ca

from ccm_casadi.model import Model

ALPHA = 0.8
ZETA = 0.1


def dynamics(x, r):
    """Return ``(f, g)`` of ``x+ = f(r, x) + g(r, x) u`` for the CSTR."""
    arrhenius = ca.exp(ALPHA * x[1] / (ALPHA + x[1]))
    f = ca.vertcat(
        0.9 * x[0] + 0.1 * r[0] * (1 - x[0]) * arrhenius + 0.1 * (1 - ZETA) * x[0],
        0.9 * x[1] + 0.1 * r[1] * (1 - x[0]) * arrhenius,
    )
    g = ca.vertcat(0, 1)
    return f, g


model = Model(
    dynamics=dynamics,
    state_box=[[0.1, 1.1], [-0.1, 1.1]],
    input_box=[[-1.0, 1.0]],
    parameter_box=[[1.15, 3.125], [1.275, 3.438]],
    dt=0.1,
    name="cstr",
    state_names=["x1 (concentration)", "x2 (temperature)"],
    input_names=["u (jacket temperature)"],
    parameter_names=["Da1", "Da2"],
    time_unit="h",
)
