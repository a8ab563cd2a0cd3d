"""The CasADi graph walker: sound on every supported operation, refuses unsupported ones."""

import casadi as ca
import numpy as np
import pytest

from ccm_casadi.affine import Affine
from ccm_casadi.errors import VerificationError
from ccm_casadi.graph import GraphProgram
from ccm_casadi.interval import Interval
from ccm_casadi.model import load_model
from ccm_casadi.network import MetricNetwork
from ccm_casadi.network_bounds import NetworkProgram


def _function():
    x = ca.SX.sym("x", 2)
    y = ca.vertcat(ca.exp(0.8 * x[1] / (0.8 + x[1])) * (1 - x[0]), ca.tanh(3 * x[0] - x[1]),
                   x[0] ** 3 - x[1] ** 2, ca.sqrt(x[0] + 2) / (x[1] + 3), ca.log(x[0] + 1.5))
    kinks = ca.fmax(x[0], x[1]) + ca.fabs(x[1]) + 2.5   # no Jacobian: its graph compares
    return ca.Function("f", [x], [ca.vertcat(y, kinks), ca.jacobian(y, x)])


@pytest.mark.parametrize("kind", ["interval", "affine"])
def test_walker_encloses_function_and_exact_jacobian(kind):
    f = _function()
    prog = GraphProgram.from_function(f)
    rng = np.random.default_rng(0)
    N = 200
    lo = rng.uniform(-0.5, 0.5, (N, 2))
    hi = lo + rng.uniform(0, 0.2, (N, 2))
    if kind == "interval":
        args = [Interval(lo[:, j], hi[:, j]) for j in range(2)]
        outs = prog(args)
        hulls = [[v if isinstance(v, Interval) else Interval.point(np.full(N, v)) for v in o]
                 for o in outs]
    else:
        args = Affine.from_box(lo, hi, [0, 1], 2)
        outs = prog(args)
        hulls = [[v.interval() if isinstance(v, Affine) else Interval.point(np.full(N, v))
                  for v in o] for o in outs]
    fm = f.map(N)
    for _ in range(20):
        X = rng.uniform(lo, hi)
        vals = [np.array(v) for v in fm(X.T)]
        # outputs of map are stacked horizontally; column-major entries per point
        for o, (r, c) in enumerate([f.size_out(0), f.size_out(1)]):
            V = vals[o].reshape(r, N, c).transpose(1, 2, 0).reshape(N, r * c)
            for j, h in enumerate(hulls[o]):
                assert np.all((h.lo <= V[:, j] + 0) & (V[:, j] <= h.hi))


def test_unsupported_operation_is_refused_before_any_bound():
    x = ca.SX.sym("x")
    with pytest.raises(VerificationError, match="no rigorous bound"):
        GraphProgram.from_function(ca.Function("f", [x], [ca.sin(x)]))


def test_layered_network_matches_the_graph_of_the_same_network():
    model = load_model("problems/cstr.py")
    net = MetricNetwork.for_model(model, hidden_layers=(6, 5))
    w = net.initial_weights(3) * 3
    graph = GraphProgram.from_function(net.casadi_function(w))
    layered = NetworkProgram.from_network(net, w)
    rng = np.random.default_rng(1)
    D = np.vstack([model.state_box, model.parameter_box])
    lo = rng.uniform(D[:, 0], D[:, 1] - 0.05, (300, 4))
    hi = lo + 0.05
    z = Affine.from_box(lo, hi, range(4), 4)
    (Mg, Kg), (Ml, Kl) = graph(z[:2], z[2:]), layered(z[:2], z[2:])
    f = net.casadi_function(w).map(300)
    for _ in range(10):
        Z = rng.uniform(lo, hi)
        M, K = (np.array(v) for v in f(Z[:, :2].T, Z[:, 2:].T))
        M = M.reshape(2, 300, 2).transpose(1, 2, 0).reshape(300, 4)
        K = K.reshape(1, 300, 2).transpose(1, 2, 0).reshape(300, 2)
        for forms_g, forms_l, V in ((Mg, Ml, M), (Kg, Kl, K)):
            for j in range(V.shape[1]):
                for form in (forms_g[j], forms_l[j]):
                    iv = form.interval()
                    assert np.all((iv.lo <= V[:, j]) & (V[:, j] <= iv.hi))
    # the two are the same enclosure up to the order of summation
    width_g = np.median([np.median(v.radius()) for v in Mg])
    width_l = np.median([np.median(v.radius()) for v in Ml])
    assert 0.7 < width_l / width_g < 1.3
