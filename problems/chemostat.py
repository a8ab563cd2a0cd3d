"""A chemostat with Monod growth, discretised by explicit Euler with 0.25 h steps.

The continuous stirred bioreactor of Bastin and Dochain, *On-line Estimation
and Adaptive Control of Bioreactors* (Elsevier, 1990), Section 1.2, and of
Smith and Waltman, *The Theory of the Chemostat* (Cambridge, 1995), Chapter 1:

    dX/dt = μ(S) X − D X,
    dS/dt = −μ(S) X / Y + D (S_in − S),      μ(S) = μ_max S / (K_s + S),

with biomass ``X`` and substrate ``S`` (g/L) and the dilution rate ``D = F/V``
(1/h) as the input. The input matrix ``g(x) = dt (−X, S_in − S)`` depends on the
state: the feed both washes biomass out and brings substrate in. The uncertain
parameters are the maximal growth rate ``μ_max`` (1/h) and the yield ``Y``
(g biomass per g substrate), whose ranges cover the values reported for
baker's yeast and E. coli on glucose (μ_max 0.4–0.6 1/h, Y 0.4–0.6).

Explicit Euler: ``x+ = x + dt (f_c(x) + g_c(x) u)`` with ``dt = 0.25`` h. The
slowest time constant is ``1/D`` (2–20 h); the fastest, substrate uptake at
low ``S`` and high ``X``, is about 0.26 h at the box's corner, where
``dt λ ≈ 0.95`` (Euler stays stable, ``dt λ < 2``, but is coarse there); near
the operating points ``dt λ ≈ 0.3``.
"""

import casadi as ca

from ccm_casadi.model import Model

DT = 0.25         # h
S_IN = 4.0        # g/L, substrate in the feed
K_S = 0.5         # g/L, half-saturation constant


def dynamics(x, r):
    """Return ``(f, g)`` of ``x+ = f(r, x) + g(r, x) u`` for the chemostat."""
    biomass, substrate = x[0], x[1]
    mu_max, yield_ = r[0], r[1]
    growth = mu_max * substrate / (K_S + substrate) * biomass
    f = ca.vertcat(biomass + DT * growth,
                   substrate - DT * growth / yield_)
    g = ca.vertcat(-DT * biomass, DT * (S_IN - substrate))
    return f, g


model = Model(
    dynamics=dynamics,
    state_box=[[1.0, 2.2], [0.2, 1.5]],
    input_box=[[0.05, 0.45]],
    parameter_box=[[0.4, 0.6], [0.4, 0.6]],
    dt=DT,
    name="chemostat",
    state_names=["X (biomass, g/L)", "S (substrate, g/L)"],
    input_names=["D (dilution rate, 1/h)"],
    parameter_names=["mu_max (1/h)", "Y (yield)"],
    time_unit="h",
)
