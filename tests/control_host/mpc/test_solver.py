"""MPC of Section III (control_host/mpc/solver.py): regulation, occlusion constraints, weak duality, warm vs
cold optimum, fallbacks. Uses the kinematic closed loop of control_host/mpc/sim.py."""

from __future__ import annotations

import numpy as np
import pytest

from common.camera import CameraIntrinsics
from common.scenario import MpcSpec
from control_host.mpc.options import MpcParams
from control_host.mpc.sim import KinematicWorld, closed_loop, square_tag
from control_host.mpc.solver import Mpc

try:
    from common.geometry import polygon_distance
except ImportError:  # pragma: no cover - the core teammate's module; exact segment distance meanwhile
    polygon_distance = None

INTR = CameraIntrinsics()
DESIRED = np.array([[580.0, 295.0], [716.0, 295.0], [716.0, 431.0], [580.0, 431.0]])  # [px]


def _segment_distance(a, b) -> float:
    """Exact distance of two convex polygons given by vertices in order (0 if they intersect)."""

    def seg_pt(p, q, x):
        d = q - p
        t = np.clip(np.dot(x - p, d) / max(np.dot(d, d), 1e-300), 0.0, 1.0)
        return float(np.linalg.norm(p + t * d - x))

    def inside(poly, x):
        s = [np.cross(poly[(i + 1) % len(poly)] - poly[i], x - poly[i]) for i in range(len(poly))]
        return all(v >= 0 for v in s) or all(v <= 0 for v in s)

    if any(inside(a, x) for x in b) or any(inside(b, x) for x in a):
        return 0.0
    ea = [(a[i], a[(i + 1) % len(a)]) for i in range(len(a))]
    eb = [(b[i], b[(i + 1) % len(b)]) for i in range(len(b))]
    for p, q in ea:  # proper edge crossings
        for r, s in eb:
            d1, d2 = np.cross(q - p, r - p), np.cross(q - p, s - p)
            d3, d4 = np.cross(s - r, p - r), np.cross(s - r, q - r)
            if d1 * d2 < 0 and d3 * d4 < 0:
                return 0.0
    return min(min(seg_pt(p, q, x) for p, q in ea for x in b), min(seg_pt(p, q, x) for p, q in eb for x in a))


def exact_distance(a, b) -> float:
    return float(polygon_distance(a, b)) if polygon_distance is not None else _segment_distance(a, b)


@pytest.fixture(scope="module")
def mpc_params() -> MpcParams:
    return MpcParams.from_spec(MpcSpec(), d_min=20.0)


def _no_wall_caps(params: MpcParams) -> MpcParams:
    """The same problem without the wall-clock caps, so results do not depend on the machine's load."""
    return MpcParams(**{**params.__dict__, "time_budget_s": 5.0, "sqp_time_cap_s": 5.0})


def test_params_from_spec_defaults_of_section_v(mpc_params):
    p = mpc_params
    assert (p.horizon, p.dt, p.q, p.q_terminal, p.d_min) == (7, 0.1, 1.0, 5.0, 20.0)
    assert p.r == (1.5e6, 1.5e6, 1.5e6, 1.0e6, 1.0e6, 1.0e6)
    assert p.solver == "sqp"
    # [control.mpc] solver reaches the MPC (it used to be documented and never read)
    assert MpcParams.from_spec(MpcSpec(solver="ipopt"), d_min=20.0).solver == "ipopt"


def test_no_occluder_closed_loop_converges_below_one_pixel():
    # lighter input weight than the paper's (R = 1e6) so that the slow perspective mode converges in a
    # few seconds; the paper's weights are exercised by the occluder tests and the benchmark
    params = MpcParams(r=(1.5e4, 1.5e4, 1.5e4, 1e4, 1e4, 1e4))
    mpc = Mpc(params, INTR)
    world = KinematicWorld(tags={0: square_tag([-0.10, -0.05, 0.8])}, velocities={}, intr=INTR)
    err = []
    for _ in range(80):  # 8 s
        res, _ = closed_loop(mpc, world, DESIRED, 1)
        assert res[0].success and not res[0].fallback
        eta, _ = world.observe(0)
        err.append(np.abs(eta[:, :2] - DESIRED).max())
        if err[-1] < 1.0:
            break
    assert err[0] > 50.0
    assert err[-1] < 1.0, f"corner error still {err[-1]:.2f} px after {len(err)} MPC steps"


def _occluder_world() -> KinematicWorld:
    """Target up-left of the desired square, a smaller occluder in front of it sitting in the way."""
    return KinematicWorld(
        tags={0: square_tag([-0.16, -0.08, 0.75]), 1: square_tag([0.0, 0.0, 0.6], 0.06)},
        velocities={0: [0.02, 0.0, 0.0]},
        intr=INTR,
    )


def test_occluder_plan_satisfies_dual_constraints_and_weak_duality(mpc_params):
    params = _no_wall_caps(mpc_params)
    mpc = Mpc(params, INTR)
    world = _occluder_world()
    d_min, N = params.d_min, params.horizon
    closest = np.inf
    for _ in range(40):
        (res,), _ = closed_loop(mpc, world, DESIRED, 1, occluder_ids=(1,))
        assert res.success and not res.fallback, res.status
        bound, slack = res.dual_bounds[1], res.slack[1]
        assert bound.shape == (N,) and slack.shape == (N,)
        assert np.all((slack >= -1e-8) & (slack <= d_min + 1e-8))
        assert np.all(bound >= d_min - slack - 1e-4)  # (20) at every stage n = 1..N
        for n in range(1, N + 1):  # weak duality: exact distance of the predicted hulls >= -xi-zeta
            d = exact_distance(res.predicted_target[n], res.predicted_occluders[1][n])
            assert d >= bound[n - 1] - 1e-6, (n, d, bound[n - 1])
        closest = min(closest, float(np.min(bound + slack - d_min)))
    assert closest < 0.5  # the occlusion constraint was active (binding) during the run


def test_predictions_follow_the_fixed_depth_euler_model(mpc_params):
    from control_host.mpc.model import centred, propagate_fixed_depth_np

    mpc = Mpc(mpc_params, INTR)
    world = _occluder_world()
    for _ in range(3):
        tgt, tw = world.observe(0)
        res = mpc.solve(tgt, tw, {1: world.observe(1)}, DESIRED)
        world.step(res.v0, mpc_params.dt)
    assert res.success
    uv = propagate_fixed_depth_np(
        centred(tgt, INTR)[:, :2], tw, res.depths["target"], res.V, mpc_params.dt, INTR
    )
    np.testing.assert_allclose(uv + [INTR.cx, INTR.cy], res.predicted_target, atol=1e-6)
    assert np.all(np.abs(res.V) <= np.asarray(mpc_params.v_max) + 1e-7)  # (19h)
    lo, hi = mpc_params.fov_margin_px, np.array([INTR.width, INTR.height]) - mpc_params.fov_margin_px
    assert np.all((res.predicted_target[1:] >= lo - 1e-6) & (res.predicted_target[1:] <= hi + 1e-6))  # (19i)


def test_warm_and_cold_solves_reach_the_same_optimum(mpc_params):
    params = _no_wall_caps(mpc_params)
    a, b = Mpc(params, INTR), Mpc(params, INTR)  # same history, so the same fixed depths z(n|k)
    world = _occluder_world()
    for k in range(6):
        tgt, tw = world.observe(0)
        occ = {1: world.observe(1)}
        ra = a.solve(tgt, tw, occ, DESIRED)
        rb = b.solve(tgt, tw, occ, DESIRED, warm_start=(k < 5))
        world.step(ra.v0, params.dt)
    assert "warm" in ra.flags and "cold" in rb.flags
    assert ra.success and rb.success
    assert abs(ra.objective - rb.objective) <= 1e-5 * abs(rb.objective)
    np.testing.assert_allclose(ra.V, rb.V, atol=2e-5)
    np.testing.assert_allclose(ra.predicted_target, rb.predicted_target, atol=1e-2)


def test_occluder_covering_the_target_returns_a_flagged_fallback(mpc_params):
    mpc = Mpc(_no_wall_caps(mpc_params), INTR)
    world = KinematicWorld(tags={0: square_tag([-0.05, 0.0, 0.8])}, velocities={}, intr=INTR)
    tgt, tw = world.observe(0)
    first = mpc.solve(tgt, tw, {}, DESIRED)
    assert first.success
    cover = KinematicWorld(tags={1: square_tag([-0.03, 0.0, 0.5], 0.1)}, velocities={}, intr=INTR).observe(1)
    res = mpc.solve(tgt, tw, {1: cover}, DESIRED)  # a bigger tag in front, fully covering the target
    assert res.fallback and not res.success and "fallback" in res.flags
    assert res.status.startswith(("infeasible", "solver_failed")), res.status
    np.testing.assert_allclose(res.V[:-1], first.V[1:])  # the shifted previous plan
    np.testing.assert_allclose(res.V[-1], 0.0)
    np.testing.assert_allclose(res.dual_bounds[1], 0.0)  # the only certified bound: d >= 0


@pytest.mark.parametrize("bad", ["nan_target", "inf_w", "bad_shape", "negative_depth", "not_numbers"])
def test_bad_state_never_raises_and_commands_zero_without_history(mpc_params, bad):
    mpc = Mpc(mpc_params, INTR)
    tgt, tw = KinematicWorld(tags={0: square_tag([0.0, 0.0, 0.7])}, velocities={}, intr=INTR).observe(0)
    occ = {}
    if bad == "nan_target":
        tgt[1, 0] = np.nan
    elif bad == "inf_w":
        tw[0, 2] = np.inf
    elif bad == "bad_shape":
        tgt = tgt[:3]
    elif bad == "negative_depth":
        occ = {2: (np.column_stack((tgt[:, :2] + 300, -np.ones(4))), np.zeros((4, 3)))}
    else:
        occ = {2: ("abc", None)}
    res = mpc.solve(tgt, tw, occ, DESIRED)
    assert res.fallback and not res.success and res.status.startswith("bad_input")
    assert np.all(res.V == 0.0) and np.all(res.v0 == 0.0)


def test_sqp_and_ipopt_reach_the_same_optimum_with_active_and_screened_constraints(mpc_params):
    base = _no_wall_caps(mpc_params).__dict__
    sqp, ipopt = Mpc(MpcParams(**base), INTR), Mpc(MpcParams(**{**base, "solver": "ipopt"}), INTR)
    world = _occluder_world()
    active_seen = screened_seen = 0
    for k in range(36):
        tgt, tw = world.observe(0)
        occ = {1: world.observe(1)}
        a, b = sqp.solve(tgt, tw, occ, DESIRED), ipopt.solve(tgt, tw, occ, DESIRED)
        assert a.success and b.success and "sqp" in a.flags and "ipopt" in b.flags
        assert abs(a.objective - b.objective) <= 1e-5 * abs(b.objective), k
        np.testing.assert_allclose(a.V, b.V, atol=1e-4)
        active_seen += int(np.any(a.slack[1] > 1e-3))
        screened_seen += int(np.all(a.dual_bounds[1] > mpc_params.d_min + 15.0))
        world.step(a.v0, mpc_params.dt)
    assert active_seen >= 3 and screened_seen >= 3


def test_occluders_entering_and_leaving_use_the_pool_and_keep_warm_starts(mpc_params):
    mpc = Mpc(_no_wall_caps(mpc_params), INTR)
    world = KinematicWorld(
        tags={
            0: square_tag([-0.16, -0.08, 0.75]),
            1: square_tag([0.0, 0.0, 0.6], 0.06),
            2: square_tag([0.2, 0.1, 0.6]),
        },
        velocities={0: [0.02, 0.0, 0.0]},
        intr=INTR,
    )
    visible = [(), (1,), (1,), (1, 2), (2,), (), (1, 2)]
    for ids in visible:
        tgt, tw = world.observe(0)
        res = mpc.solve(tgt, tw, {k: world.observe(k) for k in ids}, DESIRED)
        assert res.success and not res.fallback, res.status
        assert sorted(res.dual_bounds) == sorted(ids) == sorted(res.predicted_occluders)
        assert "warm" in res.flags or ids == ()
        world.step(res.v0, mpc_params.dt)
    assert {k[0] for k in mpc._pool} == {(), (4,), (4, 4)}  # one problem per occluder count, built once


def test_screening_far_fov_rows_and_twist_bounds_does_not_change_the_qp_solution(mpc_params, monkeypatch):
    from control_host.mpc import sqp as mpc_sqp

    params = _no_wall_caps(mpc_params)
    runs = {}

    def every_row(gs, lbg, ubg, lo, hi, xv, lbx, ubx, blo, bhi, n_fov, n_twist):
        return (lo, hi, blo, bhi)  # the full QP: every FOV row and twist bound kept

    screened = mpc_sqp.screen_rows
    for screen in (True, False):
        monkeypatch.setattr(mpc_sqp, "screen_rows", screened if screen else every_row)
        mpc, world, out = Mpc(params, INTR), _occluder_world(), []
        for _ in range(12):
            tgt, tw = world.observe(0)
            res = mpc.solve(tgt, tw, {1: world.observe(1)}, DESIRED)
            assert res.success and "sqp" in res.flags, res.status
            out.append((res.objective, res.V, res.iterations))
            world.step(res.v0, params.dt)
        runs[screen] = out
    for (fa, Va, ia), (fb, Vb, ib) in zip(runs[True], runs[False], strict=True):
        assert ia == ib  # the same iterates: the reduced QP's step is the full QP's step
        assert abs(fa - fb) <= 1e-9 * abs(fb)
        np.testing.assert_allclose(Va, Vb, atol=1e-9)


def test_iteration_cap_returns_a_feasible_flagged_plan(mpc_params):
    # sqp_max_iter = 1: the SQP stops after one step; the plan must still satisfy (19d)-(20), (19h),
    # (19i) and weak duality exactly (the certificates are exact), flagged sqp_inexact
    params = MpcParams(**{**_no_wall_caps(mpc_params).__dict__, "sqp_max_iter": 1})
    mpc, world = Mpc(params, INTR), _occluder_world()
    inexact = 0
    for _ in range(20):
        (res,), _ = closed_loop(mpc, world, DESIRED, 1, occluder_ids=(1,))
        assert res.success and not res.fallback, res.status
        assert res.iterations <= 1
        inexact += int("sqp_inexact" in res.flags)
        bound, slack = res.dual_bounds[1], res.slack[1]
        assert np.all(bound >= params.d_min - slack - 1e-6)
        assert np.all(np.abs(res.V) <= np.asarray(params.v_max) + 1e-9)
        for n in range(1, params.horizon + 1):
            d = exact_distance(res.predicted_target[n], res.predicted_occluders[1][n])
            assert d >= bound[n - 1] - 1e-6
    assert inexact >= 5
