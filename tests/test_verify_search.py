"""The search's bookkeeping: which boxes are split next, and the frontier that holds them."""

import numpy as np
import pytest

from ccm_casadi.verify import _State


def _result(lb, rng, d=3, empty=None):
    n = lb.size
    lo = rng.uniform(0, 1, (n, d))
    return {"lo": lo, "hi": lo + 0.1, "lower": lb, "split": rng.integers(0, d, n),
            "centre_rate": np.full(n, np.nan),
            "empty": np.zeros(n, dtype=bool) if empty is None else empty}


@pytest.mark.parametrize("goal,count", [(0.26, 300), (0.5, 300), (0.1, 5), (0.3, 10 ** 6),
                                        (-1.0, 10)])
def test_pick_is_the_stable_order_of_the_lowest_boxes(goal, count):
    rng = np.random.default_rng(2)
    lb = np.round(rng.normal(0.3, 0.05, 5000), 2)     # many ties, as inherited bounds give
    lb[:40] = -np.inf
    lb[40:50] = np.inf
    state = _State(None, _result(lb, rng))
    order = np.argsort(lb, kind="stable")
    expected = order[lb[order] < goal][:count]
    assert np.array_equal(state.pick(goal, count), expected)


def test_frontier_in_place_equals_the_frontier_kept_in_birth_order():
    """Rounds with discharged halves (fewer kept than split) and with all halves kept."""
    rng = np.random.default_rng(5)
    lb = np.round(rng.normal(0.3, 0.05, 3000), 2)
    state = _State(None, _result(lb, rng))
    # the reference: a list in birth order, picked by a stable sort, children appended
    ref = [(state.lo[i].copy(), state.frontier_lb[i]) for i in range(state.size)]
    for round_ in range(30):
        count = int(rng.integers(1, 400))
        pick = state.pick(0.35, count)
        order = sorted(range(len(ref)), key=lambda i: ref[i][1])          # stable
        expected = [i for i in order if ref[i][1] < 0.35][:count]
        assert [tuple(state.lo[i]) for i in pick] == [tuple(ref[i][0]) for i in expected]
        if pick.size == 0:
            break
        share = 0.9 if round_ % 2 else 0.05           # many, then few, halves discharged
        empty = rng.random(2 * pick.size) < share
        res = _result(np.round(rng.normal(0.32, 0.05, 2 * pick.size), 2), rng, empty=empty)
        inherited = np.repeat(state.frontier_lb[pick], 2)
        state.replace(pick, res)
        picked = set(expected)
        ref = [b for i, b in enumerate(ref) if i not in picked] + [
            (res["lo"][j], max(res["lower"][j], inherited[j]))
            for j in range(2 * pick.size) if not empty[j]]
        assert state.size == len(ref)
        got = sorted(zip(map(tuple, state.lo), state.frontier_lb, strict=True))
        assert got == sorted((tuple(a), b) for a, b in ref)
