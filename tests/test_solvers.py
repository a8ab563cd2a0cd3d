"""ipopt_options and SolverStats, on a real IPOPT solve."""

import casadi as ca
import pytest

from ccm_casadi.solvers import SolverStats, ipopt_options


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
