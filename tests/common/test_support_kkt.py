"""common/support_kkt.py: the support KKT system of the relaxed distance (23) and its exhaustive search
against the reference solver (quadprog supports, refinement: common.relaxed_distance), on random and
degenerate point sets; the warm-support loop on the CBF kernel's stacked layout."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common import support_kkt as K
from common.relaxed_distance import relaxed_distance

coord = st.floats(-300.0, 300.0, allow_nan=False, allow_infinity=False)


def _search(target, occluder, d1=0.1, d2=0.1):
    n0, n = len(target), len(occluder)
    allp = np.ones((n0 + n, 3))
    allp[:n0, :2], allp[n0:, :2] = target, occluder
    sol = np.full((1, 4 + n0 + n), np.nan)
    sa, sb = np.zeros(n0), np.zeros(n)
    found = K.support_search(allp[:n0], allp[n0:], sa, sb, d1, d2, sol[0])
    return found, sol[0], sa, sb


@settings(max_examples=400, deadline=None)
@given(
    target=st.lists(st.tuples(coord, coord), min_size=1, max_size=5),
    occluder=st.lists(st.tuples(coord, coord), min_size=1, max_size=5),
    shift=st.tuples(st.floats(-400, 400), st.floats(-400, 400)),
    dup=st.booleans(),
)
def test_support_search_is_the_exact_relaxed_distance(target, occluder, shift, dup):
    t = np.array(target, dtype=float)
    o = np.array(occluder, dtype=float) + np.array(shift)
    if dup:  # repeated and collinear points: degenerate supports
        o = np.vstack((o, o[:1]))[:5]
        t[-1] = t[0] if len(t) > 1 else t[-1]
    ref = relaxed_distance(t, o)
    found, sol, sa, sb = _search(t, o)
    assert found  # the unique minimiser always has supports passing the KKT test
    n0 = len(t)
    scale = max(1.0, abs(ref.value))
    assert sol[2] == pytest.approx(ref.value, abs=1e-7 * scale)
    np.testing.assert_allclose(sol[:2], ref.theta, atol=1e-6 * max(1.0, np.abs(ref.theta).max()))
    np.testing.assert_allclose(sol[3 : 3 + n0], ref.alpha, atol=1e-6)
    np.testing.assert_allclose(sol[3 + n0 : 3 + n0 + len(o)], ref.beta, atol=1e-6)
    assert np.all(sol[3 : 3 + n0 + len(o)] >= 0.0)
    assert sol[3 : 3 + n0].sum() == pytest.approx(1.0) and sol[
        3 + n0 : 3 + n0 + len(o)
    ].sum() == pytest.approx(1.0)


def test_warm_supports_that_moved_are_rejected_and_searched_again():
    t = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    o = t + [100.0, 0.0]  # nearest: target's right edge vs occluder's left edge
    allp = np.ones((8, 3))
    allp[:4, :2], allp[4:, :2] = t, o
    sup = np.zeros((1, 2, 4))
    sup[0, 0, 0] = sup[0, 1, 2] = 1.0  # wrong supports (far corners)
    sol = np.empty((1, 12))
    assert K.stacked_supports(allp, 4, 1, 4, sup, True, 0.1, 0.1, sol) == 0
    assert sol[0, -1] == 2.0  # re-solved by the search, new supports written back
    np.testing.assert_array_equal(sup[0, 0], [0, 1, 1, 0])
    np.testing.assert_array_equal(sup[0, 1], [1, 0, 0, 1])
    assert sol[0, 2] == pytest.approx(relaxed_distance(t, o).value)
    assert K.stacked_supports(allp, 4, 1, 4, sup, True, 0.1, 0.1, sol) == 0 and sol[0, -1] == 1.0  # now warm
