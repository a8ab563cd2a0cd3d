"""A continuous fermenter with two feeds, discretised by explicit Euler with 0.5 h steps.

The ethanol fermenter of Henson and Seborg, "Nonlinear control strategies for
continuous fermenters", *Chemical Engineering Science* 47(4), 821–835 (1992),
also in Henson and Seborg (eds.), *Nonlinear Process Control* (Prentice Hall,
1997), Chapter 4 (Agrawal–Lim growth kinetics with substrate and product
inhibition, Luedeking–Piret product formation):

    dX/dt = μ X − D X,
    dS/dt = −μ X / Y + D₁ S_f − D S,
    dP/dt = (α μ + β) X − D P,
    μ = μ_m (1 − P/P_m) S / (K_m + S + S²/K_i),     D = D₁ + D₂,

with biomass ``X``, substrate ``S`` and product ``P`` (g/L). Henson and Seborg
manipulate the dilution rate and the feed concentration; here, so that the
plant stays affine in its inputs, the feed is split into two streams (a common
arrangement in fed fermenters): ``u₁ = D₁``, a substrate stream at
``S_f = 20`` g/L, and ``u₂ = D₂``, a diluent (water) stream, both in 1/h. The
input matrix ``g(x) = dt [[−X, −X], [S_f − S, −S], [−P, −P]]`` depends on the
state. At ``D₁ = 0.202``, ``D₂ = 0`` and the nominal parameters the plant has the
paper's steady state ``X = 6.0``, ``S = 5.0``, ``P = 19.1``. The uncertain
parameters are the maximal growth rate ``μ_m`` (nominal 0.48 1/h) and the
biomass yield ``Y`` (nominal 0.4 g/g); the other constants are the paper's.

Explicit Euler: ``x+ = x + dt (f_c(x) + g_c(x) u)`` with ``dt = 0.5`` h
(the slowest time constant is about 5 h, the fastest about 1 h on the box).
"""

import casadi as ca

from ccm_casadi.model import Model

DT = 0.5            # h
S_F = 20.0          # g/L, substrate in the feed stream
P_M = 50.0          # g/L, product concentration that stops growth
K_M = 1.2           # g/L, saturation constant
K_I = 22.0          # g/L, substrate inhibition constant
ALPHA = 2.2         # g/g, growth-associated product yield
BETA = 0.2          # 1/h, non-growth-associated product formation


def dynamics(x, r):
    """Return ``(f, g)`` of ``x+ = f(r, x) + g(r, x) u`` for the fermenter."""
    biomass, substrate, product = x[0], x[1], x[2]
    mu_m, yield_ = r[0], r[1]
    mu = mu_m * (1 - product / P_M) * substrate / (K_M + substrate + substrate ** 2 / K_I)
    f = ca.vertcat(biomass + DT * mu * biomass,
                   substrate - DT * mu * biomass / yield_,
                   product + DT * (ALPHA * mu + BETA) * biomass)
    g = DT * ca.vertcat(ca.horzcat(-biomass, -biomass),
                        ca.horzcat(S_F - substrate, -substrate),
                        ca.horzcat(-product, -product))
    return f, g


model = Model(
    dynamics=dynamics,
    state_box=[[4.5, 7.5], [2.0, 9.0], [15.0, 24.0]],
    input_box=[[0.1, 0.3], [0.0, 0.1]],
    parameter_box=[[0.4, 0.56], [0.35, 0.45]],
    dt=DT,
    name="fermenter",
    state_names=["X (biomass, g/L)", "S (substrate, g/L)", "P (product, g/L)"],
    input_names=["D1 (substrate feed, 1/h)", "D2 (diluent feed, 1/h)"],
    parameter_names=["mu_m (1/h)", "Y (yield)"],
    time_unit="h",
)
