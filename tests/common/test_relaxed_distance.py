"""common/relaxed_distance.py: the relaxed distance (23) with both gradients (24)-(30).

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

from common.geometry import polygon_distance
from common.relaxed_distance import kkt_gradient, relaxed_distance, relaxed_distance_kkt
from tests.common.test_geometry import D1, D2, pair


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
