"""control_host/cbf/filter.py: psi terms against an independent construction, QP behaviour, bad input, and the
closed loop on the kinematic model (22) with the filter sampled at 30 Hz."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
import quadprog
from hypothesis import given, settings
from hypothesis import strategies as st

from common.camera import CameraIntrinsics, image_interaction_matrix, image_point_velocity_matrix
from common.errors import InvalidArgumentError
from common.geometry import polygon_distance
from common.relaxed_distance import relaxed_distance_kkt
from common.scenario import CbfSpec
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


def test_mixed_point_counts_use_the_generic_path():
    params = CbfParams(d_min=20.0, margin=10.0)
    f = CbfFilter(params, INTR)
    target = tag((600.0, 360.0), 50.0, 0.6)
    tri = tag((760.0, 360.0), 30.0, 0.4)[:3]
    quad = tag((400.0, 360.0), 30.0, 0.4)
    v_nom = np.array([0.01, 0.02, 0.0, 0.0, 0.1, 0.0])
    res = f.filter(v_nom, target, {1: tri, 2: quad})
    for j, occ in ((1, tri), (2, quad)):
        h, psi0, psi1 = reference_psi(params, target, occ, v_nom)
        assert res.h[j] == pytest.approx(h, rel=1e-9)
        assert res.psi0[j] == pytest.approx(psi0, rel=1e-6)
        np.testing.assert_allclose(res.psi1[j], psi1, rtol=1e-6, atol=1e-6 * np.abs(psi1).max())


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


def test_infeasible_returns_minimum_violation_velocity_and_flags_it():
    params = CbfParams(d_min=20.0, v_max=(0.05, 0.05, 0.05, 0.1, 0.1, 0.1))
    f = CbfFilter(params, INTR)
    target = tag((640.0, 360.0), 50.0, 0.5)
    occ = {
        1: tag((760.0, 360.0), 50.0, 0.4),
        2: tag((520.0, 360.0), 50.0, 0.4),
        3: tag((640.0, 250.0), 50, 0.4),
    }
    v_nom = np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0])
    res = f.filter(v_nom, target, occ)
    assert res.infeasible and "infeasible" in res.flags and not res.nonfinite
    assert not np.allclose(res.v_cbf, v_nom)
    assert np.all(np.abs(res.v_cbf) <= np.asarray(params.v_max) + 1e-9)
    rows = np.stack([res.psi1[j] / np.linalg.norm(res.psi1[j]) for j in sorted(occ)])
    rhs = np.array([(res.margin[j] - res.psi0[j]) / np.linalg.norm(res.psi1[j]) for j in sorted(occ)])

    def violation(v):
        return float(np.sum(np.maximum(rhs - rows @ v, 0.0) ** 2))

    assert max(res.slack.values()) > 0.0
    rng = np.random.default_rng(0)
    for _ in range(300):  # no velocity inside the bounds violates less (up to the penalty weight)
        cand = rng.uniform(-1, 1, 6) * np.asarray(params.v_max)
        assert violation(res.v_cbf) <= violation(cand) + 1e-3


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


def test_params_from_spec_and_validation():
    spec = CbfSpec()
    p = CbfParams.from_spec(spec, d_min=20.0)
    assert (p.gamma, p.W, p.delta1, p.delta2, p.margin) == (
        spec.gamma,
        spec.W,
        spec.delta1,
        spec.delta2,
        spec.margin,
    )
    assert p.v_max == tuple(spec.v_max) and p.h_offset == pytest.approx(400.2)
    for kwargs, arg in (
        ({"d_min": 0.0}, "d_min"),
        ({"W": -1.0}, "W"),
        ({"v_max": (1.0,) * 5}, "v_max"),
        ({"gamma": np.nan}, "gamma"),
    ):
        with pytest.raises(InvalidArgumentError) as err:
            CbfParams(**kwargs)
        assert err.value.argument == arg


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


def test_bench_cbf_reports_json_and_agrees_with_the_literal_reference(capfd):
    import argparse
    import json

    from control_host.cbf import bench as bench_cbf

    parser = argparse.ArgumentParser()
    bench_cbf.add_arguments(parser)
    assert (
        bench_cbf.run(
            parser.parse_args(
                [
                    "--occluders",
                    "2",
                    "--states",
                    "120",
                    "--episode",
                    "60",
                    "--json",
                    "--margin-model",
                    "heuristic",
                ]
            )
        )
        == 0
    )
    out = json.loads(capfd.readouterr().out.strip().splitlines()[-1])
    assert out["states"] == 120 and out["occluders"] == 2
    for key in ("median_us", "p99_us", "speedup"):
        assert out[key] > 0.0
    assert out["reference"]["median_us"] > 0.0
    assert out["median_abs_dv_vs_reference"] < 1e-6  # same answer as OSQP + KKT (29) + OSQP (37)


# ----------------------------------------------------------------------------- compiled kernel


@pytest.mark.parametrize("m", [1, 3, 10])
def test_compiled_kernel_matches_the_numpy_path(m):
    """control_host/cbf/kernel.py (numba) and the plain numpy/float path give the same filter step on
    consecutive realistic frames (warm supports, moved supports, cold starts, QP and closed-form cases)."""
    from control_host.cbf import kernel as cbf_kernel
    from control_host.cbf.bench import make_states

    if not cbf_kernel.AVAILABLE:
        pytest.skip("numba is not installed")
    params = CbfParams(d_min=20.0, v_max=(0.3, 0.3, 0.3, 1.0, 1.0, 1.0))
    fast, plain = CbfFilter(params, INTR), CbfFilter(params, INTR)
    plain.use_kernel = False
    kinds = set()
    for v, tgt, occ in make_states(m, 400, 200, seed=m):
        a, b = fast.filter(v, tgt, occ), plain.filter(v, tgt, occ)
        assert not a.nonfinite and not b.nonfinite
        assert set(a.flags) - {"qp_fallback"} == set(b.flags) - {"qp_fallback"}
        np.testing.assert_allclose(
            a.v_cbf, b.v_cbf, rtol=0, atol=1e-6
        )  # OSQP eps 1e-10, ill-conditioned rows
        for j in occ:
            assert a.h[j] == pytest.approx(b.h[j], rel=1e-9, abs=1e-6)
            assert a.psi0[j] == pytest.approx(b.psi0[j], rel=1e-9, abs=1e-6)
            # Delta_j at the returned twist, which agrees to ~1e-8 (OSQP): |dDelta/dV| ~ 1e4 px^2/s per m/s
            assert a.margin[j] == pytest.approx(b.margin[j], rel=1e-6, abs=1e-3)
            scale = 1e-9 * float(np.linalg.norm(b.psi1[j])) + 1e-9  # relative to the row: cold starts differ
            np.testing.assert_allclose(a.psi1[j], b.psi1[j], rtol=0, atol=scale)  # by refinement only
        assert all(np.isfinite(a.v_cbf))
        kinds.add("closed_form" if "closed_form" in a.flags else "qp" if "active" in a.flags else "free")
    # every branch of the screen was exercised (with ten occluders every frame needs the QP)
    assert kinds == {"closed_form", "qp", "free"} if m <= 3 else "qp" in kinds


def test_compiled_kernel_is_deterministic_and_keeps_no_state_in_its_outputs():
    from control_host.cbf.bench import make_states

    params = CbfParams(d_min=20.0)
    states = make_states(3, 60, 60, seed=7)
    runs = []
    for _ in range(2):
        f = CbfFilter(params, INTR)
        runs.append([f.filter(v, t, o) for v, t, o in states])
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a.v_cbf, b.v_cbf)
        assert a.h == b.h and a.flags == b.flags
    first = runs[0][0]
    kept = {j: x.copy() for j, x in first.psi1.items()}
    runs[0][-1].v_cbf[:] = 99.0  # results are copies, not views of the filter's buffers
    assert all(np.array_equal(first.psi1[j], kept[j]) for j in kept)


@pytest.mark.parametrize("where", ["target_nan", "occluder_inf", "occluder_depth", "twist_nan", "twist_huge"])
def test_compiled_path_rejects_bad_input_like_the_general_path(where):
    target = tag((640.0, 360.0), 50.0, 0.5)
    occ = {4: tag((900.0, 360.0), 30.0, 0.4), 2: tag((300.0, 300.0), 30.0, 0.6)}
    v = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.0])
    if where == "target_nan":
        target[1, 0] = np.nan
    elif where == "occluder_inf":
        occ[2][3, 1] = np.inf
    elif where == "occluder_depth":
        occ[4][0, 2] = 0.0
    elif where == "twist_nan":
        v[3] = np.nan
    else:
        v[0] = 2e3
    fast, plain = CbfFilter(CbfParams(), INTR), CbfFilter(CbfParams(), INTR)
    plain.use_kernel = False
    a, b = fast.filter(v, target, occ), plain.filter(v, target, occ)
    assert a.nonfinite and a.flags == b.flags  # the same named reason, e.g. bad_occluders[2]
    np.testing.assert_array_equal(a.v_cbf, np.zeros(6))


# ----------------------------------------------------------------------------- issue 15


def test_incompatible_rows_keep_the_most_urgent_exactly_and_relax_the_other():
    """Occluders on both sides of the target, both inside d_min: evading one means moving toward the other
    within the speed limits. The nearer one (smaller h, more urgent) is kept exactly and certified; only
    the other is relaxed."""
    f = CbfFilter(CbfParams(d_min=20.0, margin=1.0, v_max=(0.3,) * 6), INTR)
    occ = {1: tag((640 - 50 - 15 - 30, 360), 30, 0.4), 2: tag((640 + 50 + 18 + 30, 360), 30, 0.4)}
    res = f.filter(np.zeros(6), tag((640, 360), 50, 0.5), occ)
    assert res.h[1] < res.h[2] < 0.0
    assert "relaxed" in res.flags and not res.infeasible
    assert res.certified == {1: True, 2: False} and res.slack[1] == 0.0 and res.slack[2] > 0.1
    assert res.psi0[1] + res.psi1[1] @ res.v_cbf - res.margin[1] >= -1e-6 * np.linalg.norm(res.psi1[1])
    assert np.all(np.abs(res.v_cbf) <= 0.3 + 1e-9)


def test_estimated_model_uses_w_hat_and_per_point_error_bounds():
    """psi_0 = gamma h - dF/deta S w_hat - sum_p |dF/deta_p Sbar_p| W_p against a literal construction."""
    from control_host.cbf.params import PointMotion

    rng = np.random.default_rng(4)
    target, occ = tag((600.0, 380.0), 50.0, 0.7), tag((760.0, 300.0), 35.0, 0.45)
    w0, w1 = rng.uniform(-0.03, 0.03, (4, 3)), rng.uniform(-0.03, 0.03, (4, 3))
    s0, s1 = rng.uniform(0, 0.01, 4), rng.uniform(0, 0.01, 4)
    params = CbfParams(d_min=20.0, velocity_model="estimated", w_error=0.004, w_sigma=2.0)
    res = CbfFilter(params, INTR).filter(
        np.zeros(6), target, {1: occ}, PointMotion(w0, s0), {1: PointMotion(w1, s1)}
    )
    r = relaxed_distance_kkt(target[:, :2], occ[:, :2], params.delta1, params.delta2)
    grad = np.vstack((r.grad_target, r.grad_occluder))  # (8,2)
    S = image_point_velocity_matrix(np.vstack((target, occ)), INTR)  # (8,2,3)
    gS = np.einsum("pk,pkc->pc", grad, S)
    W_p = 0.004 + 2.0 * np.r_[s0, s1]
    h = r.value - params.h_offset
    psi0 = (
        params.gamma * h - float(np.sum(gS * np.vstack((w0, w1)))) - float(np.linalg.norm(gS, axis=1) @ W_p)
    )
    assert res.psi0[1] == pytest.approx(psi0, rel=1e-7, abs=1e-6)
    paper = CbfFilter(CbfParams(d_min=20.0), INTR).filter(np.zeros(6), target, {1: occ})
    assert paper.psi0[1] < res.psi0[1]  # the scalar W over sqrt(N) stacked points costs more here


def test_estimated_model_with_the_ekf_covariance_uses_its_ellipsoid():
    """With w_cov: psi_0's robust term is the support function of the ball w_error plus the w_sigma-sigma
    ellipsoid, sum_p (|g_p| w_error + w_sigma sqrt(g_p P_p g_p^T)), g_p = dF/deta_p Sbar_p; a point whose
    estimate has not converged (largest sigma > w_trust_std) falls back to the paper's (0, W)."""
    from control_host.cbf.params import PointMotion

    rng = np.random.default_rng(5)
    target, occ = tag((600.0, 380.0), 50.0, 0.7), tag((760.0, 300.0), 35.0, 0.45)
    w0, w1 = rng.uniform(-0.03, 0.03, (4, 3)), rng.uniform(-0.03, 0.03, (4, 3))
    A = rng.normal(size=(8, 3, 3)) * rng.uniform(0.001, 0.01, (8, 1, 1))
    cov = A @ A.transpose(0, 2, 1)  # anisotropic, like the EKF's (z the loosest or not)
    params = CbfParams(d_min=20.0, velocity_model="estimated", w_error=0.002, w_sigma=2.0)
    f = CbfFilter(params, INTR)
    res = f.filter(
        np.zeros(6), target, {1: occ}, PointMotion(w0, w_cov=cov[:4]), {1: PointMotion(w1, w_cov=cov[4:])}
    )
    r = relaxed_distance_kkt(target[:, :2], occ[:, :2], params.delta1, params.delta2)
    grad = np.vstack((r.grad_target, r.grad_occluder))
    gS = np.einsum("pk,pkc->pc", grad, image_point_velocity_matrix(np.vstack((target, occ)), INTR))
    robust = (
        0.002 * np.linalg.norm(gS, axis=1).sum() + 2.0 * np.sqrt(np.einsum("pc,pcd,pd->p", gS, cov, gS)).sum()
    )
    psi0 = params.gamma * (r.value - params.h_offset) - float(np.sum(gS * np.vstack((w0, w1)))) - robust
    assert res.robust[1] == pytest.approx(robust, rel=1e-7)
    assert res.psi0[1] == pytest.approx(psi0, rel=1e-7, abs=1e-6)
    # the ellipsoid is tighter than the ball of its largest sigma (what w_std alone gives)
    sd = np.sqrt(np.linalg.eigvalsh(cov)[:, -1])
    ball = f.filter(np.zeros(6), target, {1: occ}, PointMotion(w0, sd[:4]), {1: PointMotion(w1, sd[4:])})
    assert ball.robust[1] > res.robust[1]
    # a new track (sigma above w_trust_std) counts as the paper's w_hat = 0, |w| <= W
    loose = cov.copy()
    loose[4:] *= (2.0 * params.w_trust_std / sd[4:].min()) ** 2
    res2 = f.filter(
        np.zeros(6), target, {1: occ}, PointMotion(w0, w_cov=cov[:4]), {1: PointMotion(w1, w_cov=loose[4:])}
    )
    robust2 = robust - (
        0.002 * np.linalg.norm(gS[4:], axis=1).sum()
        + 2.0 * np.sqrt(np.einsum("pc,pcd,pd->p", gS[4:], cov[4:], gS[4:])).sum()
    )
    robust2 += params.W * np.linalg.norm(gS[4:], axis=1).sum()
    assert res2.robust[1] == pytest.approx(robust2, rel=1e-7)
    bad = f.filter(np.zeros(6), target, {1: occ}, PointMotion(w0, w_cov=-cov[:4]), {})
    assert bad.nonfinite and "bad_target_motion" in bad.flags  # not a covariance: rejected, zero twist


def test_an_occluder_centred_on_the_target_is_relaxed_not_a_solver_failure():
    """theta = 0 (a small occluder exactly centred on the target, d = 0): psi_1 ~ 0, so the normalised row's
    rhs is ~1e14; relaxing it must still give a finite twist within the limits, flagged infeasible (not
    the 'solver_failed' stop it was: the hypothesis case of the literal-construction test)."""
    params = CbfParams(d_min=20.0, margin=50.0, v_max=(0.3, 0.3, 0.3, 1.0, 1.0, 1.0))
    f = CbfFilter(params, INTR)
    target, occ = tag((300.0, 150.0), 59.0, 0.3125), tag((300.0 + 1e-9, 150.0 + 1e-9), 10.0, 0.28125)
    res = f.filter(np.zeros(6), target, {3: occ, 5: occ + [300.0, 0.0, 0.0]})
    assert not res.nonfinite and "solver_failed" not in res.flags, res.flags
    assert res.h[3] < 0.0 and res.slack[3] > 0.0 and not res.certified[3]
    assert np.all(np.isfinite(res.v_cbf)) and np.all(np.abs(res.v_cbf) <= np.asarray(params.v_max) + 1e-9)
