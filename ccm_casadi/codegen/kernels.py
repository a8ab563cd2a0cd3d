"""The CasADi-generated kernels of one quadrature node of the geodesic energy."""

from __future__ import annotations

import casadi as ca

__all__ = ["node_kernels", "work_sizes"]


def node_kernels(metric: ca.Function, n: int, l: int) -> tuple[list[ca.Function], str]:
    """Per-quadrature-node kernels of ``phi = vᵀ M(gamma, r) v`` and their C code.

    ``ccm_k_node_point(gamma, v, r) -> (phi, ∇_w phi, tril ∇²_w phi, K v,
    ∂(K v)/∂w)`` with ``w = (gamma, v)``, ``ccm_k_node_gradient`` (the same
    without the Hessian), ``ccm_k_node_energy -> phi`` and
    ``ccm_k_node_control -> (phi, K v)``. Generating one node and looping over
    the nodes in C keeps the code ``Q`` times smaller than inlining the whole
    energy, and as fast.

    Parameters
    ----------
    metric : casadi.Function
        ``(x (n x 1), r (l x 1)) -> (M (n x n), K (m x n))``, evaluable on ``SX``
        (expand an ``MXFunction`` first).
    n : int
        Number of states.
    l : int
        Number of parameters.

    Returns
    -------
    funs : list of casadi.Function
        The four kernels, in the order point, gradient, energy, control.
    code : str
        Their C code (``casadi.CodeGenerator``, without header or exports).
    """
    gam, v, r = ca.SX.sym("gamma", n), ca.SX.sym("v", n), ca.SX.sym("r", l)
    M, K = metric(gam, r)
    M, K = ca.SX(M), ca.SX(K)
    Ms = 0.5 * (M + M.T)
    Mv = ca.mtimes(Ms, v)
    phi = ca.dot(v, Mv)
    h_gg, g_g = ca.hessian(phi, gam)
    h_vg = 2 * ca.jacobian(Mv, gam)  # d²phi / dv_i dgamma_j
    hess = ca.vertcat(ca.horzcat(h_gg, h_vg.T), ca.horzcat(h_vg, 2 * Ms))
    grad = ca.vertcat(g_g, 2 * Mv)
    kv = ca.mtimes(K, v)
    dkv = ca.horzcat(ca.jacobian(kv, gam), K)
    args, names = [gam, v, r], ["gamma", "v", "r"]
    opts = {"cse": True}
    # the gradient kernel takes d phi / d gamma by forward mode, sharing the
    # tangents with d(K v) / d gamma (cheaper than reverse mode here)
    eye = ca.DM.eye(n)
    g_fwd = ca.vertcat(*[ca.jtimes(phi, gam, eye[:, i]) for i in range(n)])
    funs = [
        ca.Function("ccm_k_node_point", args,
                    [phi, ca.densify(grad), ca.densify(ca.tril(hess)), ca.densify(kv),
                     ca.densify(dkv)], names, ["phi", "grad", "hess", "Kv", "dKv"], opts),
        ca.Function("ccm_k_node_gradient", args,
                    [phi, ca.densify(ca.vertcat(g_fwd, 2 * Mv)), ca.densify(kv),
                     ca.densify(dkv)], names, ["phi", "grad", "Kv", "dKv"], opts),
        ca.Function("ccm_k_node_energy", args, [phi], names, ["phi"], opts),
        ca.Function("ccm_k_node_control", args, [phi, ca.densify(ca.mtimes(K, v))], names,
                    ["phi", "Kv"], opts),
    ]
    gen = ca.CodeGenerator("ccm_controller.c", {
        "with_header": False, "with_export": False, "prefix": "ccm_k_", "casadi_int": "int",
        "indent": 2})
    for fun in funs:
        gen.add(fun)
    return funs, gen.dump()


def work_sizes(funs: list[ca.Function]) -> dict:
    """Work array sizes the C driver allocates on the stack, shared by all kernels.

    Parameters
    ----------
    funs : list of casadi.Function
        The kernels of :func:`node_kernels`.

    Returns
    -------
    dict
        ``{"sz_arg", "sz_res", "sz_iw", "sz_w"}``: the largest of each over the
        kernels, at least 1.
    """
    return {k: max(1, max(int(getattr(f, k)()) for f in funs))
            for k in ("sz_arg", "sz_res", "sz_iw", "sz_w")}
