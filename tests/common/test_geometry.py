"""common/geometry.py: the exact polygon distance (13) against its dual (support-function) form; bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import InvalidArgumentError
from common.geometry import polygon_distance
from common.relaxed_distance import relaxed_distance, relaxed_distance_kkt

D1 = D2 = 0.1


def dual_distance(a, b):
    """max(0, max_n min_{i,l} n.(a_i - b_l)) over the finitely many candidate normals (eq. 18 in 2-D):
    the directions of the difference points and the normals of every pair of them."""
    p = (a[:, None, :] - b[None, :, :]).reshape(-1, 2)
    e = (p[None, :, :] - p[:, None, :]).reshape(-1, 2)
    normals = np.vstack((np.column_stack((-e[:, 1], e[:, 0])), p))
    length = np.linalg.norm(normals, axis=1)
    normals = normals[length > 0] / length[length > 0, None]
    normals = np.vstack((normals, -normals))
    if normals.shape[0] == 0:
        return 0.0
    return max(0.0, float(np.max(np.min(normals @ p.T, axis=1))))


# ----------------------------------------------------------------------------- point-set strategies

coord = st.floats(-150.0, 150.0, allow_nan=False, allow_infinity=False)
point = st.tuples(coord, coord)


@st.composite
def point_set(draw, max_size=6):
    """Random (usually non-convex: interior points) sets, with repeated and collinear degenerate cases."""
    kind = draw(st.sampled_from(["convex", "random", "random", "repeated", "collinear", "single"]))
    if kind == "single":
        pts = [draw(point)]
    elif kind == "convex":  # vertices of a convex polygon: sorted angles on an ellipse
        n = draw(st.integers(3, max_size))
        angles = np.sort(np.array(draw(st.lists(st.floats(0.0, 2 * np.pi), min_size=n, max_size=n))))
        rx, ry = draw(st.floats(5.0, 120.0)), draw(st.floats(5.0, 120.0))
        c = np.array(draw(point))
        pts = [tuple(c + [rx * np.cos(t), ry * np.sin(t)]) for t in angles]
    elif kind == "collinear":
        p, q = np.array(draw(point)), np.array(draw(point))
        ts = draw(st.lists(st.floats(-1.0, 2.0), min_size=2, max_size=max_size))
        pts = [tuple(p + t * (q - p)) for t in ts]
    else:
        pts = draw(st.lists(point, min_size=1, max_size=max_size))
        if kind == "repeated":
            pts = pts + pts[: draw(st.integers(1, len(pts)))]
    return np.array(pts, dtype=float)


@st.composite
def pair(draw):
    a = draw(point_set())
    b = draw(point_set())
    mode = draw(st.sampled_from(["free", "free", "touching", "overlapping"]))
    if mode == "touching":  # share a point exactly
        b = b - b[0] + a[draw(st.integers(0, len(a) - 1))]
    elif mode == "overlapping":
        b = b - b.mean(axis=0) + a.mean(axis=0)
    offset = np.array(draw(st.tuples(st.floats(300.0, 900.0), st.floats(200.0, 500.0))))
    return a + offset, b + offset  # absolute pixel coordinates, as on the wire


# ----------------------------------------------------------------------------- exact distance


def test_polygon_distance_known_cases():
    sq = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    assert polygon_distance(sq, sq + [25.0, 0.0]) == pytest.approx(15.0)
    assert polygon_distance(sq, sq + [13.0, 14.0]) == pytest.approx(5.0)  # corner to corner
    assert polygon_distance(sq, sq + [10.0, 3.0]) == 0.0  # touching edges
    assert polygon_distance(sq, sq + [5.0, 5.0]) == 0.0  # overlapping
    assert polygon_distance(sq, [[5.0, 5.0]]) == 0.0  # point inside
    assert polygon_distance([[0.0, 0.0]], [[3.0, 4.0]]) == pytest.approx(5.0)
    assert polygon_distance([[0.0, 0.0], [2.0, 2.0]], [[0.0, 2.0], [2.0, 0.0]]) == 0.0  # crossing segments
    assert polygon_distance([[0.0, 0.0], [4.0, 0.0]], [[2.0, 3.0], [2.0, 3.0]]) == pytest.approx(3.0)
    # non-convex input: the interior point must not matter
    assert polygon_distance(np.vstack((sq, [[5.0, 5.0]])), sq + [25.0, 0.0]) == pytest.approx(15.0)


@settings(max_examples=800, deadline=None)
@given(pair())
def test_polygon_distance_matches_dual_form(ab):
    a, b = ab
    d = polygon_distance(a, b)
    assert d == pytest.approx(dual_distance(a, b), rel=1e-9, abs=1e-7)
    assert d == pytest.approx(polygon_distance(b, a), rel=1e-12, abs=1e-9)


# ----------------------------------------------------------------------------- relaxed distance


# ----------------------------------------------------------------------------- eq. (34)


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "call, argument",
    [
        (lambda: polygon_distance([[0.0, 0.0, 0.0]], [[1.0, 1.0]]), "a"),
        (lambda: polygon_distance([[0.0, 0.0]], [[np.nan, 1.0]]), "b"),
        (lambda: polygon_distance(np.zeros((0, 2)), [[1.0, 1.0]]), "a"),
        (lambda: relaxed_distance([[0.0, 0.0]], [[1.0, np.inf]]), "occluder"),
        (lambda: relaxed_distance("x", [[1.0, 1.0]]), "target"),
        (lambda: relaxed_distance([[0.0, 0.0]], [[1.0, 1.0]], delta1=0.0), "delta1"),
        (lambda: relaxed_distance_kkt([[0.0, 0.0]], [[1.0, 1.0]], delta2=-1.0), "delta2"),
    ],
)
def test_bad_input_names_the_argument(call, argument):
    with pytest.raises(InvalidArgumentError) as err:
        call()
    assert err.value.argument == argument
