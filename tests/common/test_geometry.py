"""common/geometry.py: exact polygon distance (13) and relaxed distance (23) with both gradients.

Independent references: the dual (support-function) form of the distance, quadprog on the QP (23),
central finite differences, and the paper's KKT sensitivity system (29).
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import quadprog
from hypothesis import given, settings
from hypothesis import strategies as st

from common.errors import InvalidArgumentError
from common.geometry import polygon_distance
from common.relaxed_distance import kkt_gradient, relaxed_distance, relaxed_distance_kkt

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


def quadprog_relaxed(a, b, d1=D1, d2=D2):
    c = a.mean(axis=0)
    a, b = a - c, b - c
    n0, n1 = len(a), len(b)
    C = np.hstack((a.T, -b.T))
    H = 2.0 * (C.T @ C + np.diag(np.r_[np.full(n0, d1), np.full(n1, d2)]))
    E = np.zeros((n0 + n1, 2))
    E[:n0, 0] = 1.0
    E[n0:, 1] = 1.0
    return quadprog.solve_qp(
        H, np.zeros(n0 + n1), np.hstack((E, np.eye(n0 + n1))), np.r_[1.0, 1.0, np.zeros(n0 + n1)], meq=2
    )[1]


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


def _fd_gradient(a, b, h=4e-6):
    """Central differences with one Richardson step (h and h/2): the third derivative of h_tilde scales
    like |theta|^2 / delta^2, so plain central differences are not accurate enough near duplicates."""

    def central(step):
        g = np.zeros((len(a) + len(b), 2))
        for k in range(len(a) + len(b)):
            for c in range(2):
                ap, bp, am, bm = a.copy(), b.copy(), a.copy(), b.copy()
                if k < len(a):
                    ap[k, c] += step
                    am[k, c] -= step
                else:
                    bp[k - len(a), c] += step
                    bm[k - len(a), c] -= step
                g[k, c] = (relaxed_distance(ap, bp).value - relaxed_distance(am, bm).value) / (2 * step)
        return g

    return (4.0 * central(h / 2) - central(h)) / 3.0


@settings(max_examples=1200, deadline=None)
@given(pair())
def test_relaxed_distance_exact_and_both_gradients_agree(ab):
    a, b = ab
    r = relaxed_distance(a, b)
    k = relaxed_distance_kkt(a, b)
    assert r.kkt_residual < 1e-9
    assert r.value == pytest.approx(quadprog_relaxed(a, b), rel=1e-9, abs=1e-9)
    assert r.value >= polygon_distance(a, b) ** 2 - 1e-9 * max(1.0, r.value)  # h_tilde >= d^2
    assert np.isclose(r.alpha.sum(), 1.0) and np.isclose(r.beta.sum(), 1.0)
    assert r.alpha.min() >= 0.0 and r.beta.min() >= 0.0
    g = np.vstack((r.grad_target, r.grad_occluder))
    gk = np.vstack((k.grad_target, k.grad_occluder))
    scale = max(1.0, float(np.abs(g).max()))
    assert np.abs(g - gk).max() <= 1e-6 * scale
    assert k.value == pytest.approx(r.value, rel=1e-9, abs=1e-9)


@settings(max_examples=150, deadline=None)
@given(pair())
def test_gradients_match_central_finite_differences(ab):
    a, b = ab
    r = relaxed_distance(a, b)
    k = relaxed_distance_kkt(a, b)
    g = np.vstack((r.grad_target, r.grad_occluder))
    gk = np.vstack((k.grad_target, k.grad_occluder))
    fd = _fd_gradient(a, b)
    scale = max(1.0, float(np.abs(g).max()))
    assert np.abs(g - fd).max() <= 2e-5 * scale, (g, fd)  # closed form (Danskin)
    assert np.abs(gk - fd).max() <= 2e-5 * scale, (gk, fd)  # KKT sensitivity (29)-(30)


def test_nonsmooth_point_every_encapsulating_active_set_gives_the_same_gradient():
    """Where a weight leaves the support (strict complementarity fails), (29) with either active set
    agrees with Danskin: h_tilde is C1, so one CBF constraint per occluder is exact."""
    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(40):
        a = rng.uniform(0, 60, (4, 2)) + 400.0
        b0 = rng.uniform(0, 60, (4, 2)) + 400.0
        shift = rng.normal(size=2)
        shift *= 120.0 / np.linalg.norm(shift)

        def supports(t, a=a, b0=b0, shift=shift):
            r = relaxed_distance(a, b0 + t * shift)
            return r, (r.active_alpha, r.active_beta)

        lo, hi = 0.0, 1.0
        s_lo, s_hi = supports(lo)[1], supports(hi)[1]
        if s_lo == s_hi:
            continue
        for _ in range(60):  # bisection to the support change
            mid = 0.5 * (lo + hi)
            if supports(mid)[1] == s_lo:
                lo = mid
            else:
                hi = mid
        r_lo, set_lo = supports(lo)
        _, set_hi = supports(hi)
        b = b0 + lo * shift
        c = a.mean(axis=0)
        g_danskin = np.vstack((r_lo.grad_target, r_lo.grad_occluder))
        scale = max(1.0, float(np.abs(g_danskin).max()))
        for act in (set_lo, set_hi):
            _, _, g = kkt_gradient(a - c, b - c, act[0], act[1], D1, D2)
            assert np.abs(g - g_danskin).max() <= 1e-5 * scale
        checked += 1
    assert checked >= 10


# ----------------------------------------------------------------------------- eq. (34)

D_MIN = 20.0


@st.composite
def near_boundary_pair(draw):
    a, b = draw(pair())
    # move b so that the exact distance is close to d_min (where (34) can fail)
    d = polygon_distance(a, b)
    direction = b.mean(axis=0) - a.mean(axis=0)
    if np.linalg.norm(direction) < 1e-6:
        direction = np.array([1.0, 0.0])
    direction /= np.linalg.norm(direction)
    target = D_MIN + draw(st.floats(-0.5, 0.5))
    for _ in range(30):  # secant on the shift along the centre line
        if abs(d - target) < 1e-9:
            break
        b = b + (target - d) * direction
        d = polygon_distance(a, b)
    return a, b


def _h(a, b, offset):
    return relaxed_distance(a, b).value - offset


@settings(max_examples=700, deadline=None)
@given(near_boundary_pair())
def _h_nonnegative_implies_distance_at_least_dmin(counts, ab):
    a, b = ab
    counts["examples"] += 1
    if _h(a, b, D_MIN**2 + D1 + D2) >= 0.0:
        counts["h_nonnegative"] += 1
        assert polygon_distance(a, b) >= D_MIN - 1e-9


def test_h_nonnegative_implies_distance_at_least_dmin():
    counts = Counter()
    _h_nonnegative_implies_distance_at_least_dmin(counts)
    # the implication is only tested where h >= 0: that branch must really be taken, often
    assert counts["examples"] >= 500 and counts["h_nonnegative"] >= 0.2 * counts["examples"], (
        counts
    )  # ~33 % here


def test_converse_of_34_fails_and_the_papers_squared_offset_is_not_safe():
    # d >= d_min but h < 0 (the relaxation is conservative):
    a = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]]) + 500.0
    b = a + [10.0 + D_MIN + 0.001, 0.0]  # parallel edges: h_tilde ~ d^2 + (delta1 + delta2) / 2
    assert polygon_distance(a, b) >= D_MIN
    assert _h(a, b, D_MIN**2 + D1 + D2) < 0.0
    # eq. (32) as printed subtracts delta^2: single points at d slightly below d_min give h >= 0
    p, q = np.array([[500.0, 300.0]]), np.array([[500.0 + np.sqrt(D_MIN**2 - 0.1), 300.0]])
    assert polygon_distance(p, q) < D_MIN
    assert _h(p, q, D_MIN**2 + D1**2 + D2**2) >= 0.0
    assert _h(p, q, D_MIN**2 + D1 + D2) < 0.0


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
