"""control_host/estimation.py: EKF and DOB of Remark 1 on synthetic trajectories with known w, and the
TagTracker's keep/drop behaviour. Trajectories are exact rigid-body kinematics of camera-frame points
(P' = -v - omega x P + w) integrated at 1 kHz, sampled at 30 Hz."""

from __future__ import annotations

import numpy as np
import pytest

from common.camera import CameraIntrinsics, feature_rates
from common.errors import InvalidArgumentError
from common.scenario import EstimatorSpec
from control_host.estimation import (
    DisturbanceObserver,
    PointEkf,
    TagTracker,
    point_rates,
    transition_jacobian,
)

INTR = CameraIntrinsics(fx=910.4, fy=880.0, cx=648.3, cy=362.5)
TWIST = np.array([0.02, -0.01, 0.015, 0.05, -0.04, 0.08])
W_TRUE = np.array([0.03, -0.02, 0.01])


def trajectory(p0, w, twist, frames, rate=30.0):
    """Yield (t, eta_bar) at the camera rate for a point with camera-frame velocity w."""
    P = np.array(p0, dtype=float)
    dt = 1e-3
    steps = int(round(1.0 / rate / dt))
    t = 0.0
    out = [(t, np.r_[INTR.project(P[None])[0], P[2]])]
    for _ in range(frames):
        for _ in range(steps):
            P = P + dt * (-twist[:3] - np.cross(twist[3:], P) + w)
            t += dt
        out.append((t, np.r_[INTR.project(P[None])[0], P[2]]))
    return out


def test_point_rates_and_jacobian():
    x = np.array([700.0, 300.0, 0.7, 0.01, -0.02, 0.03])
    np.testing.assert_allclose(
        point_rates(x, TWIST, INTR), feature_rates(x[None, :3], TWIST, x[None, 3:], INTR)[0], rtol=1e-12
    )
    J = transition_jacobian(x, TWIST, INTR)
    h = 1e-6
    for k in range(6):
        e = np.zeros(6)
        e[k] = h * max(1.0, abs(x[k]))
        fd = (point_rates(x + e, TWIST, INTR) - point_rates(x - e, TWIST, INTR)) / (2 * e[k])
        np.testing.assert_allclose(J[:, k], fd, rtol=1e-6, atol=1e-8)


def test_ekf_converges_to_true_w_and_predicts_through_missed_frames():
    rng = np.random.default_rng(3)
    spec = EstimatorSpec(process_noise=0.05, pixel_noise=0.5, depth_noise=0.005)
    traj = trajectory([0.05, -0.03, 0.6], W_TRUE, TWIST, 150)
    ekf = PointEkf(INTR, traj[0][1], traj[0][0], spec)
    errors = []
    for k, (t, eta) in enumerate(traj[1:], start=1):
        if 90 <= k < 105:  # half a second without measurements: predict only
            ekf.predict(t, TWIST)
            if k == 104:
                # prediction error after 0.5 s blind stays at a few pixels (w is known by now)
                assert np.abs(ekf.eta_bar[:2] - eta[:2]).max() < 3.0
                assert abs(ekf.eta_bar[2] - eta[2]) < 0.01
            continue
        meas = eta + rng.normal(0.0, [0.5, 0.5, 0.005])
        ekf.update(meas, t, TWIST)
        if k > 60:
            errors.append(np.linalg.norm(ekf.w - W_TRUE))
    # stated tolerance: after 2 s, |w_hat - w| < 8 mm/s (w itself is 37 mm/s) with 0.5 px / 5 mm noise
    assert np.median(errors) < 0.008
    assert np.linalg.norm(ekf.w - W_TRUE) < 0.012


def test_dob_converges_to_true_w():
    traj = trajectory([-0.08, 0.04, 0.8], W_TRUE, TWIST, 120)
    dob = DisturbanceObserver(INTR, alpha=6.0)
    errs = []
    for t, eta in traj:
        dob.update(eta, t, TWIST)
        errs.append(np.linalg.norm(dob.w_hat - W_TRUE))
    # stated tolerance: exponential convergence (rate alpha): < 2 mm/s after 1 s, < 0.5 mm/s after 4 s
    assert errs[0] > 0.03
    assert errs[30] < 0.002
    assert errs[-1] < 0.0005


def test_dob_with_the_papers_printed_signs_diverges():
    """Documented deviation: the printed DOB (w_hat = m + alpha p, m' = -alpha L_d (J V - S w_hat)) has
    L_d S = +I, so its error grows like e^{+alpha t}; ours (same p, L_d, flipped signs) converges."""
    traj = trajectory([-0.08, 0.04, 0.8], W_TRUE, TWIST, 30)
    alpha = 6.0

    def p_and_ld(e):
        ux, uy, z = e[0] - INTR.cx, e[1] - INTR.cy, e[2]
        p = np.array([-ux * z / INTR.fx, -uy * z / INTR.fy, -z])
        ld = np.array(
            [[-z / INTR.fx, 0.0, -ux / INTR.fx], [0.0, -z / INTR.fy, -uy / INTR.fy], [0.0, 0.0, -1.0]]
        )
        return p, ld

    w_hat = np.zeros(3)
    m = w_hat - alpha * p_and_ld(traj[0][1])[0]
    for (t0, e0), (t1, e1) in zip(traj[:-1], traj[1:], strict=True):
        _, ld = p_and_ld(e0)
        m = m - (t1 - t0) * alpha * ld @ point_rates(np.r_[e0, w_hat], TWIST, INTR)
        w_hat = m + alpha * p_and_ld(e1)[0]
    assert np.linalg.norm(w_hat - W_TRUE) > 10 * np.linalg.norm(W_TRUE)


def test_tag_tracker_keeps_then_drops_unseen_tags():
    spec = EstimatorSpec(target_timeout_s=0.45)  # every unseen tag's image-space filters: 0.45 s
    tracker = TagTracker(INTR, spec, target_id=0)
    pts = [
        trajectory(p, W_TRUE if k == 1 else np.zeros(3), TWIST, 60)
        for k, p in enumerate([[0.0, 0.0, 0.6], [0.1, 0.0, 0.5]])
    ]
    corner = np.array([[-0.01, -0.01, 0.0], [0.01, -0.01, 0.0], [0.01, 0.01, 0.0], [-0.01, 0.01, 0.0]])
    for k in range(61):
        t = pts[0][k][0]
        tracker.predict_all(t, TWIST)
        for tag_id in (0, 1):
            if tag_id == 1 and k > 30:
                continue  # occluder disappears after 1 s
            if tag_id == 0 and k > 45:
                continue  # target lost at 1.5 s
            base = pts[tag_id][k][1]
            eta = np.array([base + [c[0] * 1000, c[1] * 1000, 0.0] for c in corner])
            tracker.update(tag_id, eta, t)
        if k == 40:  # occluder unseen for 0.33 s: still predicted, with its velocity estimate
            occ = tracker.get(1)
            assert occ is not None and 0.3 < occ.age_s < 0.4
            assert occ.eta_bar.shape == (4, 3) and occ.w.shape == (4, 3)
            assert np.abs(occ.w.mean(axis=0) - W_TRUE).max() < 0.02
        if k == 50:  # occluder unseen 0.67 s > keep: dropped; target unseen 0.17 s: kept
            assert tracker.get(1) is None
            assert tracker.get(0) is not None
    assert tracker.get(0) is None  # target unseen 0.5 s > 0.45 s
    assert tracker.ids() == []


def test_bad_input_names_the_argument():
    tracker = TagTracker(INTR)
    with pytest.raises(InvalidArgumentError) as err:
        tracker.update(0, np.zeros((4, 2)), 0.0)
    assert err.value.argument == "eta_bar"
    with pytest.raises(InvalidArgumentError) as err:
        tracker.update(0, [[1.0, 2.0, -1.0]] * 4, 0.0)
    assert err.value.argument == "eta_bar"
    with pytest.raises(InvalidArgumentError) as err:
        tracker.predict_all(1.0, [0.0] * 5)
    assert err.value.argument == "twist"
    with pytest.raises(InvalidArgumentError) as err:
        tracker.predict_all(np.nan, [0.0] * 6)
    assert err.value.argument == "t_s"
    with pytest.raises(InvalidArgumentError) as err:
        PointEkf(INTR, [1.0, 2.0, np.nan], 0.0)
    assert err.value.argument == "eta_bar"
    with pytest.raises(InvalidArgumentError) as err:
        DisturbanceObserver(INTR, alpha=0.0)
    assert err.value.argument == "alpha"
