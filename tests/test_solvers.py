"""ipopt_options and SolverStats, on a real IPOPT solve; BufferedCall."""

import pickle

import casadi as ca
import numpy as np
import pytest

from ccm_casadi.solvers import BufferedCall, SolverStats, ipopt_options


def test_options_merge_user_settings_last():
    opts = ipopt_options(tol=1e-6, max_iter=5, extra={"tol": 1e-3, "mu_init": 0.1},
                         error_on_fail=False)
    assert opts["ipopt.tol"] == 1e-3 and opts["ipopt.max_iter"] == 5
    assert opts["ipopt.mu_init"] == 0.1 and opts["error_on_fail"] is False
    assert opts["ipopt.sb"] == "yes" and opts["print_time"] is False
    assert "ipopt.tol" not in ipopt_options()


@pytest.mark.parametrize("max_iter, success", [(50, True), (1, False)])
def test_stats_from_a_solve(max_iter, success):
    x = ca.SX.sym("x")
    solver = ca.nlpsol("s", "ipopt", {"x": x, "f": (x - 2) ** 4 + x ** 2},
                       ipopt_options(max_iter=max_iter, error_on_fail=False))
    solver(x0=10.0)
    stats = SolverStats.from_casadi(solver.stats(), seconds=0.5)
    assert stats.success is success
    assert stats.status == ("Solve_Succeeded" if success else "Maximum_Iterations_Exceeded")
    assert stats.iterations == max_iter if not success else stats.iterations > 1
    assert stats.seconds == 0.5 and stats.solver == "ipopt"
    assert SolverStats.from_casadi(solver.stats()).seconds >= 0.0


def test_buffered_call_gives_casadis_values_to_the_bit():
    x, A = ca.SX.sym("x", 3), ca.SX.sym("A", 2, 3)
    f = ca.Function("f", [x, A], [ca.sin(A @ x) * ca.exp(x[0]), ca.densify(ca.jacobian(A @ x, x))])
    call = BufferedCall(f)
    rng = np.random.default_rng(0)
    for _ in range(3):  # the buffer is reused: every call reads its new arguments
        xv, Av = rng.normal(size=3), rng.normal(size=(2, 3))
        y, J = call(xv, Av)
        ref_y, ref_J = f(xv, Av)
        np.testing.assert_array_equal(y, np.array(ref_y).ravel())
        np.testing.assert_array_equal(J.reshape(2, 3, order="F"), np.array(ref_J))
    single = BufferedCall(ca.Function("g", [x], [ca.sumsqr(x)]))
    assert single([1.0, 2.0, 3.0]).tolist() == [14.0]
    again = pickle.loads(pickle.dumps(call))  # the buffer is rebuilt in the new process
    np.testing.assert_array_equal(again(xv, Av)[0], y)
    with pytest.raises(ValueError, match="dense"):
        BufferedCall(ca.Function("h", [x], [ca.jacobian(ca.sin(x), x)]))
