"""The search's bookkeeping: which boxes are split next."""

import numpy as np
import pytest

from ccm_casadi.verify import _State


@pytest.mark.parametrize("goal,count", [(0.26, 300), (0.5, 300), (0.1, 5), (0.3, 10 ** 6),
                                        (-1.0, 10)])
def test_pick_is_the_stable_order_of_the_lowest_boxes(goal, count):
    rng = np.random.default_rng(2)
    lb = np.round(rng.normal(0.3, 0.05, 5000), 2)     # many ties, as inherited bounds give
    lb[:40] = -np.inf
    lb[40:50] = np.inf
    state = _State.__new__(_State)
    state.frontier_lb = lb
    order = np.argsort(lb, kind="stable")
    expected = order[lb[order] < goal][:count]
    assert np.array_equal(state.pick(goal, count), expected)
