"""control_host/cbf/motion.py: velocity_model "estimated" -- psi_0 with the estimator's w_hat and per-point
error bounds (ball, EKF covariance ellipsoid, unconverged tracks) against a literal construction."""

from __future__ import annotations

import numpy as np
import pytest

from common.camera import image_point_velocity_matrix
from common.relaxed_distance import relaxed_distance_kkt
from control_host.cbf.filter import CbfFilter
from control_host.cbf.params import CbfParams, PointMotion
from tests.control_host.cbf.test_filter import INTR, tag


def test_estimated_model_uses_w_hat_and_per_point_error_bounds():
    """psi_0 = gamma h - dF/deta S w_hat - sum_p |dF/deta_p Sbar_p| W_p against a literal construction."""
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
