"""control_host/cbf/filter.py: psi terms against an independent construction, the (37) answer against quadprog,
bad input, and the closed loop on the kinematic model (22) with the filter sampled at 30 Hz. (Kernel vs
reference: test_kernel.py; distances per step: test_distances.py; incompatible rows: test_qp.py; the estimated motion: test_motion.py.)"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
import quadprog
from hypothesis import given, settings
from hypothesis import strategies as st

from common.camera import CameraIntrinsics, image_interaction_matrix, image_point_velocity_matrix
from common.geometry import polygon_distance
from common.relaxed_distance import relaxed_distance_kkt
from control_host.cbf.filter import CbfFilter
from control_host.cbf.params import CbfParams, PointMotion

INTR = CameraIntrinsics(fx=910.4, fy=905.0, cx=648.3, cy=362.5)
SQ = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


def tag(center_px, half_px, z):
    return np.column_stack((SQ * half_px + center_px, np.full(4, z)))


def reference_psi(params: CbfParams, target, occluder, v_nom):
    """psi_0, psi_1 of eq. (33) built literally: stacked J_j, block-diagonal S_j, KKT gradient (29)."""
    r = relaxed_distance_kkt(target[:, :2], occluder[:, :2], params.delta1, params.delta2)
    grad = np.concatenate((r.grad_target.ravel(), r.grad_occluder.ravel()))
    pts = np.vstack((target, occluder))
    Jj = image_interaction_matrix(pts, INTR).reshape(-1, 6)
    Sbar = image_point_velocity_matrix(pts, INTR)
    n = pts.shape[0]
    Sj = np.zeros((2 * n, 3 * n))
    for i in range(n):
        Sj[2 * i : 2 * i + 2, 3 * i : 3 * i + 3] = Sbar[i]
    h = r.value - (params.d_min**2 + params.delta1 + params.delta2)
    psi0 = params.gamma * h - params.W * math.sqrt(n) * np.linalg.norm(grad @ Sj)
    return h, psi0, grad @ Jj


@settings(max_examples=150, deadline=None)
@given(
    cx=st.floats(300, 1000),
    cy=st.floats(150, 600),
    dx=st.floats(-250, 250),
    dy=st.floats(-250, 250),
    ht=st.floats(20, 80),
    ho=st.floats(10, 80),
    zt=st.floats(0.3, 2.0),
    zo=st.floats(0.2, 2.0),
    v=st.lists(st.floats(-0.2, 0.2), min_size=6, max_size=6),
)
def _psi_terms_and_constraints_match_the_literal_construction(counts, cx, cy, dx, dy, ht, ho, zt, zo, v):
    params = CbfParams(d_min=20.0, margin=50.0, v_max=(0.3, 0.3, 0.3, 1.0, 1.0, 1.0))
    f = CbfFilter(params, INTR)
    target = tag((cx, cy), ht, zt)
    occ = tag((cx + dx, cy + dy), ho, zo)
    v_nom = np.asarray(v)
    jitter = np.array([1.5, -0.7, 0.0])
    f.filter(v_nom, target + jitter, {3: occ - jitter, 5: occ + [300.0, 0.0, 0.0]})  # warms the supports
    res = f.filter(v_nom, target, {3: occ, 5: occ + [300.0, 0.0, 0.0]})  # the warm (stacked) path
    h, psi0, psi1 = reference_psi(params, target, occ, v_nom)
    assert res.h[3] == pytest.approx(h, rel=1e-9, abs=1e-6)
    assert res.psi0[3] == pytest.approx(psi0, rel=1e-6, abs=1e-6)
    np.testing.assert_allclose(res.psi1[3], psi1, rtol=1e-6, atol=1e-6 * max(1.0, np.abs(psi1).max()))
    assert not res.nonfinite
    counts["examples"] += 1
    if all(res.certified.values()):
        counts["feasible"] += 1
        _, psi0b, psi1b = reference_psi(params, target, occ + [300.0, 0.0, 0.0], v_nom)
        assert psi0b + psi1b @ res.v_cbf - params.margin >= -1e-6 * max(1.0, np.linalg.norm(psi1b))
        lhs = psi0 + psi1 @ res.v_cbf - params.margin
        assert lhs >= -1e-6 * max(1.0, np.linalg.norm(psi1))  # (37) holds to 1e-6 (normalised row)
        assert np.all(np.abs(res.v_cbf) <= np.asarray(params.v_max) + 1e-9)
        # the answer is (37)'s exact optimum (closed-form shortcuts and OSQP alike): compare with quadprog
        rows = np.stack((psi1 / np.linalg.norm(psi1), psi1b / np.linalg.norm(psi1b)))
        rhs = np.array(
            [(params.margin - psi0) / np.linalg.norm(psi1), (params.margin - psi0b) / np.linalg.norm(psi1b)]
        )
        vmax = np.asarray(params.v_max)
        C = np.vstack((rows, np.eye(6), -np.eye(6))).T
        exact = quadprog.solve_qp(2.0 * np.eye(6), 2.0 * v_nom, C, np.r_[rhs, -vmax, -vmax])[0]
        np.testing.assert_allclose(res.v_cbf, exact, atol=1e-6)
        if min(psi0 + psi1 @ v_nom, psi0b + psi1b @ v_nom) >= params.margin and np.all(
            np.abs(v_nom) <= np.asarray(params.v_max)
        ):
            np.testing.assert_array_equal(res.v_cbf, v_nom)  # nominal already safe: passed unchanged


def test_psi_terms_and_constraints_match_the_literal_construction():
    counts = Counter()
    _psi_terms_and_constraints_match_the_literal_construction(counts)
    # (37) and the optimum are only checked on feasible QPs: that branch must really be taken, often
    assert counts["examples"] >= 100 and counts["feasible"] >= 0.3 * counts["examples"], counts  # ~60 % here


def test_active_constraint_is_the_exact_projection():
    """Single active constraint, no bounds: V_cbf = V_nom + max(0, rhs - a.V_nom) a / |a|^2."""
    params = CbfParams(d_min=20.0, margin=100.0)
    f = CbfFilter(params, INTR)
    target = tag((600.0, 360.0), 50.0, 0.6)
    occ = tag((600.0 + 50 + 25 + 30, 360.0), 25.0, 0.4)
    v_nom = np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0])  # occluder (closer) slides left into the target
    res = f.filter(v_nom, target, {1: occ})
    a, b = res.psi1[1], params.margin - res.psi0[1]
    assert a @ v_nom < b  # the nominal is unsafe
    expected = v_nom + (b - a @ v_nom) * a / (a @ a)
    np.testing.assert_allclose(res.v_cbf, expected, rtol=1e-7, atol=1e-9)
    assert res.active[1] and "active" in res.flags and not res.infeasible


@settings(max_examples=200, deadline=None)
@given(
    v=st.lists(st.one_of(st.floats(), st.just(np.nan)), min_size=0, max_size=7),
    bad_target=st.sampled_from(["nan", "shape", "depth", "ok"]),
)
def test_never_raises_on_bad_input_and_stops(v, bad_target):
    f = CbfFilter(CbfParams(), INTR)
    target = tag((640.0, 360.0), 50.0, 0.5)
    if bad_target == "nan":
        target[1, 0] = np.nan
    elif bad_target == "shape":
        target = target[:, :2]
    elif bad_target == "depth":
        target[2, 2] = -0.1
    res = f.filter(v, target, {1: tag((900.0, 360.0), 30.0, 0.4)})
    good_v = len(v) == 6 and all(np.isfinite(x) and abs(x) <= 1e3 for x in v)
    if good_v and bad_target == "ok":
        assert not res.nonfinite
    else:
        assert res.nonfinite and "nonfinite" in res.flags
        np.testing.assert_array_equal(res.v_cbf, np.zeros(6))


def test_bad_occluder_and_garbage_mapping_do_not_raise():
    f = CbfFilter(CbfParams(), INTR)
    target = tag((640.0, 360.0), 50.0, 0.5)
    for occ in ({1: [[np.inf, 0, 1]] * 4}, {1: "x"}, None, {1: np.zeros((0, 3))}):
        res = f.filter(np.zeros(6), target, occ)
        assert res.nonfinite
        np.testing.assert_array_equal(res.v_cbf, np.zeros(6))


def test_no_occluders_passes_nominal_through_bounds():
    f = CbfFilter(CbfParams(v_max=(0.1,) * 6), INTR)
    res = f.filter([0.5, 0, 0, 0, 0, -0.05], tag((640.0, 360.0), 50.0, 0.5), {})
    np.testing.assert_allclose(res.v_cbf, [0.1, 0, 0, 0, 0, -0.05])
    assert res.h == {} and not res.infeasible and "bounded" in res.flags


# ----------------------------------------------------------------------------- closed loop on (22)


def _simulate(filtered: bool, seconds: float = 4.0, noise_px: float | None = None, **model):
    """Target tag at 0.6 m, occluder tag at 0.4 m moving left at 2 cm/s; the nominal camera twist also
    slides the (closer) occluder left into the target. Exact point kinematics at 1 kHz; V held between
    filter calls at 30 Hz. noise_px: the filter sees EKF estimates (control_host.estimation.TagTracker)
    fed with pixel measurements carrying that Gaussian noise, not the exact features.
    Returns the exact polygon distance [px] at every millisecond."""
    from control_host.estimation import TagTracker

    params = CbfParams(d_min=20.0, gamma=20.0, W=0.021, v_max=(0.3, 0.3, 0.3, 1.0, 1.0, 1.0), **model)
    f = CbfFilter(params, INTR)
    tracker = TagTracker(INTR, target_id=0)
    rng = np.random.default_rng(3)
    corners = np.column_stack((SQ * 0.05, np.zeros(4)))
    target = corners + [0.0, 0.0, 0.6]
    occ = corners * 0.6 + [0.16, 0.01, 0.4]
    w_occ = np.array([-0.02, 0.0, 0.0])  # |w| = 0.02 <= W
    v_nom = np.array([0.03, 0.0, 0.0, 0.0, 0.0, 0.0])
    dt, period = 1e-3, 33
    v = v_nom
    dists = []
    flags = set()
    for k in range(int(seconds / dt)):
        eta_t = np.column_stack((INTR.project(target), target[:, 2]))
        eta_o = np.column_stack((INTR.project(occ), occ[:, 2]))
        dists.append(polygon_distance(eta_t[:, :2], eta_o[:, :2]))
        if filtered and k % period == 0:
            if noise_px is not None:  # measure, fuse, and filter on the estimates
                t_s = k * dt
                tracker.predict_all(t_s, v)
                for tid, e in ((0, eta_t), (1, eta_o)):
                    meas = e.copy()
                    meas[:, :2] += rng.normal(0.0, noise_px, size=(4, 2))
                    tracker.update(tid, meas, t_s)
                tt, to = tracker.get(0), tracker.get(1)
                eta_t, eta_o = tt.eta_bar, to.eta_bar
                motion = PointMotion(tt.w, tt.w_std), {1: PointMotion(to.w, to.w_std)}
            else:
                motion = PointMotion(np.zeros((4, 3))), {1: PointMotion(np.tile(w_occ, (4, 1)))}
            res = f.filter(v_nom, eta_t, {1: eta_o}, *motion)
            flags.update(res.flags)
            v = res.v_cbf
        lin, ang = v[:3], v[3:]
        target = target + dt * (-lin - np.cross(ang, target))
        occ = occ + dt * (-lin - np.cross(ang, occ) + w_occ)
    return np.array(dists), flags


def test_closed_loop_keeps_the_margin_while_the_nominal_violates_it():
    d_free, _ = _simulate(filtered=False)
    d_safe, flags = _simulate(filtered=True)
    assert d_free[0] > 40.0 and d_safe[0] > 40.0
    assert d_free.min() < 20.0 - 5.0  # the nominal drives the occluder onto the target
    assert d_safe.min() >= 20.0 - 0.5
    assert d_safe.min() < 35.0  # it let the occluder come close (not just stopping far away)
    assert "active" in flags and "infeasible" not in flags


def test_closed_loop_with_the_estimator_in_the_loop_keeps_the_margin():
    """The same run with the filter fed EKF estimates of 0.3 px-noisy measurements: the margin holds
    within 1 px (the estimate's error), while the unfiltered run violates it by more than 5 px."""
    d_safe, flags = _simulate(filtered=True, noise_px=0.3)
    assert d_safe.min() >= 20.0 - 1.0
    assert d_safe.min() < 35.0 and "active" in flags and "infeasible" not in flags
