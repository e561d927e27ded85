"""control_host/cbf/margin.py: the sampled-data margin is a bound (property test against fine integration).

For thousands of random geometries (target and occluder quadrilaterals at 0.3-1.0 m, gaps near d_min,
nearly parallel edges on purpose), held twists up to the filter's limits, estimated point velocities and
true point velocities that wander anywhere inside their error set during the hold (the ball |b| <= W_p
plus, in half the estimated-model cases, an anisotropic ellipsoid q^T Q^-1 q <= 1 like the EKF's), the true point
dynamics (5) are integrated with RK4 on 30 sub-steps (1.1 ms) of the 1/30 s hold, and at every sub-step
c(t) = hdot + gamma h (exact relaxed distance, Danskin gradient, true velocities) is compared with the
sampled certificate psi_0 + psi_1 V - Delta. The bound must never fail; no margin and the old heuristic do.
"""

from __future__ import annotations

import math

import numpy as np

from common.camera import (
    CameraIntrinsics,
    image_interaction_matrix,
    image_point_velocity_matrix,
    interaction_matrix,
    point_velocity_matrix,
)
from control_host.cbf import kernel as cbf_kernel
from control_host.cbf import margin as cbf_margin

INTR = CameraIntrinsics()
T = 1.0 / 30.0
GAMMA = 5.0
D1 = D2 = 0.1
H_OFF = 20.0**2 + D1 + D2


def _quad(rng, centre, half):
    ang = rng.uniform(0, 2 * np.pi)
    base = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * half
    base *= rng.uniform(0.8, 1.2, (4, 1))  # not quite square: perspective-like corners
    c, s = math.cos(ang), math.sin(ang)
    return base @ np.array([[c, s], [-s, c]]) + centre, ang


def random_case(rng):
    """(allp (8,3), V (6,), w_hat (8,3), W_p (8,), estimated, Q (8,3,3)): target then occluder, gap ~ 15-60
    px; Q the error ellipsoid's shape [m^2/s^2] (0 in the paper's model and half the estimated cases)."""
    tc = rng.uniform([350.0, 200.0], [950.0, 520.0])
    th = rng.uniform(25.0, 70.0)
    tgt, ang = _quad(rng, tc, th)
    half = rng.uniform(20.0, 55.0)
    direction = rng.uniform(0, 2 * np.pi)
    occ, _ = _quad(rng, np.zeros(2), half)
    if rng.random() < 0.4:  # parallel edges: the support switches fastest
        c, s = math.cos(ang), math.sin(ang)
        occ = (np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * half) @ np.array(
            [[c, s], [-s, c]]
        )
        direction = ang + rng.integers(4) * np.pi / 2 + rng.normal(0, 0.02)
    u = np.array([math.cos(direction), math.sin(direction)])
    # push the occluder out along u until the polygons are ~gap apart
    gap = rng.uniform(15.0, 60.0)
    occ = occ + tc
    proj = (tgt @ u).max() - (occ @ u).min()
    occ = occ + (proj + gap) * u
    zt, zo = rng.uniform(0.5, 1.0), rng.uniform(0.3, 0.8)
    allp = np.vstack(
        (
            np.column_stack((tgt, zt + rng.normal(0, 0.01, 4))),
            np.column_stack((occ, zo + rng.normal(0, 0.01, 4))),
        )
    )
    V = np.r_[rng.uniform(-0.3, 0.3, 3), rng.uniform(-1.0, 1.0, 3)] * rng.choice([0.0, 0.1, 0.5, 1.0])
    model = rng.integers(2)
    w_hat = np.zeros((8, 3))
    if model:
        w_hat[:4] = rng.uniform(-0.05, 0.05, 3)
        w_hat[4:] = rng.uniform(-0.05, 0.05, 3)
    W_p = np.full(8, rng.choice([0.0, 0.005, 0.015, 0.05]))
    Q = np.zeros((8, 3, 3))
    if model and rng.random() < 0.5:  # per point a random anisotropic ellipsoid (EKF-like: z the loosest)
        for p in range(8):
            R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
            sd = rng.choice([0.003, 0.01, 0.03]) * rng.uniform([0.3, 0.3, 1.0], [1.0, 1.0, 3.0])
            Q[p] = R @ np.diag(sd**2) @ R.T
    return allp, V, w_hat, W_p, bool(model), Q


def _relaxed(allp, sup):
    sol = np.zeros((1, 12))
    if not cbf_kernel.pair_solve(allp, 4, 1, 4, sup, sol):
        raise AssertionError("relaxed distance not solved")
    return sol


def _rates(x, V, w):
    """Eq. (5) for every point of every case: x (G,P,3), V (G,6), w (G,P,3) -> (G,P,3) [px/s, m/s]."""
    G, P = x.shape[:2]
    flat = x.reshape(-1, 3)
    J = interaction_matrix(flat, INTR).reshape(G, P, 3, 6)
    S = point_velocity_matrix(flat, INTR).reshape(G, P, 3, 3)
    return np.einsum("gpij,gj->gpi", J, V) - np.einsum("gpij,gpj->gpi", S, w)


def sampled_certificate(allp, V, w_hat, W_p, estimated, sol, Q):
    """psi_0 + psi_1 V (eq. 33; the estimated model moves S w_hat into psi_0, per-point W_p) and R_k."""
    th = sol[0, :2]
    sig = np.r_[sol[0, 3:7], -sol[0, 7:11]]
    J = image_interaction_matrix(allp, INTR)
    S = image_point_velocity_matrix(allp, INTR)
    g = 2.0 * sig[:, None] * th[None, :]  # dF/deta per point (P,2)
    gS = np.einsum("pk,pkc->pc", g, S)
    if estimated:
        robust = float(np.sum(np.linalg.norm(gS, axis=1) * W_p))
        robust += float(np.sum(np.sqrt(np.maximum(np.einsum("pc,pcd,pd->p", gS, Q, gS), 0.0))))
        known = float(np.einsum("pk,pkc,pc->", g, J[:, :, :3], -w_hat))
    else:
        robust = float(W_p[0] * math.sqrt(8) * np.linalg.norm(gS))
        known = 0.0
    h = sol[0, 2] - H_OFF
    return GAMMA * h + float(np.einsum("pk,pkc,c->", g, J, V)) + known - robust, robust


def motion_rows(w_hat, W_p, Q):
    """The kernel's (P, MOTION_COLS) motion rows: w_hat, W_p, Q11, Q22, Q33, Q12, Q13, Q23."""
    return np.column_stack(
        (w_hat, W_p, Q[:, 0, 0], Q[:, 1, 1], Q[:, 2, 2], Q[:, 0, 1], Q[:, 0, 2], Q[:, 1, 2])
    )


def margins(allp, V, w_hat, W_p, sol, robust, Q):
    pt = np.zeros((8, cbf_margin.PT_COLS))
    motion = motion_rows(w_hat, W_p, Q)
    cbf_margin.point_hold(allp, V, motion, INTR.fx, INTR.fy, INTR.cx, INTR.cy, T, pt)
    drop = cbf_margin.pair_drop(allp, 4, 4, 4, pt, sol, 0, D1, D2, GAMMA, T)
    bound = max(0.0, drop - robust)
    # the old heuristic: T (2 gamma |theta| s + 2 s^2), s = max rel |Jbar V| + W (|Sbar_0|_F + |Sbar_j|_F)
    J = image_interaction_matrix(allp, INTR)
    jv = J @ V
    rel = np.linalg.norm(jv[:4, None] - jv[None, 4:], axis=2).max()
    fro = np.linalg.norm(J[:, :, :3], axis=(1, 2))
    s = rel + W_p[0] * (fro[:4].max() + fro[4:].max())
    heuristic = T * (2 * GAMMA * np.linalg.norm(sol[0, :2]) * s + 2 * s * s)
    return bound, heuristic


def worst_hold(cases, rng, substeps=30):
    """min over the hold of c(t) = hdot + gamma h per case: the true point dynamics (5) integrated by RK4
    on `substeps` steps of the hold, all cases at once; the objects' velocities are re-drawn 6 times on
    the boundary of their error set (w_hat + b + q, |b| = W_p, q on the ellipsoid Q): at random, or (half
    the cases) in the direction that lowers hdot fastest at that instant."""
    x = np.array([c[0] for c in cases])
    V = np.array([c[1] for c in cases])
    w_hat = np.array([c[2] for c in cases])
    W_p = np.array([c[3] for c in cases])
    Q = np.array([c[5] for c in cases])  # (G, 8, 3, 3)
    ev, R = np.linalg.eigh(Q)
    L = R * np.sqrt(np.maximum(ev, 0.0))[..., None, :]  # L L^T = Q, exactly 0 for Q = 0
    G = len(cases)
    dt = T / substeps
    sups = [np.ones((1, 2, 4)) for _ in range(G)]
    worst = np.full(G, math.inf)
    w = None
    adversarial = rng.random(G) < 0.5  # half the cases: the velocities that lower hdot fastest
    for k in range(substeps + 1):
        sols = [_relaxed(x[g], sups[g]) for g in range(G)]
        if k % (substeps // 6) == 0:
            d = rng.normal(size=(G, 8, 3))
            u = rng.normal(size=(G, 8, 3))
            q = np.einsum(
                "gpij,gpj->gpi", L, u / np.linalg.norm(u, axis=2, keepdims=True)
            )  # on the ellipsoid
            for g in np.flatnonzero(adversarial):  # w_p - w_hat_p along Sbar_p^T sigma_p theta (hdot's slope)
                sig = np.r_[sols[g][0, 3:7], -sols[g][0, 7:11]]
                Sb = image_point_velocity_matrix(x[g], INTR)
                grad = np.einsum("k,pkc->pc", sols[g][0, :2], Sb) * sig[:, None]
                d[g] = np.where(np.abs(sig)[:, None] > 0, grad, d[g])
                qg = np.einsum("pij,pj->pi", Q[g], grad)  # the ellipsoid's point furthest along grad
                gq = np.sqrt(np.maximum(np.einsum("pi,pi->p", grad, qg), 0.0))
                q[g] = np.where(
                    (np.abs(sig) > 0)[:, None] & (gq > 0)[:, None], qg / np.maximum(gq, 1e-300)[:, None], q[g]
                )
            w = w_hat + W_p[:, :, None] * d / np.maximum(np.linalg.norm(d, axis=2, keepdims=True), 1e-300) + q
        rates = _rates(x, V, w)
        for g in range(G):
            sol = sols[g]
            sig = np.r_[sol[0, 3:7], -sol[0, 7:11]]
            hdot = 2.0 * float(sol[0, :2] @ (sig @ rates[g, :, :2]))
            worst[g] = min(worst[g], hdot + GAMMA * (sol[0, 2] - H_OFF))
        if k == substeps:
            break
        k2 = _rates(x + 0.5 * dt * rates, V, w)
        k3 = _rates(x + 0.5 * dt * k2, V, w)
        k4 = _rates(x + dt * k3, V, w)
        x = x + dt / 6.0 * (rates + 2 * k2 + 2 * k3 + k4)
    return worst


def run_property(n_cases, seed):
    """(cert, Delta bound, Delta heuristic, min c over the hold, paper model, cert - Delta blind to the
    ellipsoid, has an ellipsoid) per case."""
    rng = np.random.default_rng(seed)
    cases = [random_case(rng) for _ in range(n_cases)]
    rows = []
    for allp, V, w_hat, W_p, est, Q in cases:
        sol = _relaxed(allp, np.ones((1, 2, 4)))
        cert, robust = sampled_certificate(allp, V, w_hat, W_p, est, sol, Q)
        bound, heur = margins(allp, V, w_hat, W_p, sol, robust, Q)
        # the same certificate and bound blind to the ellipsoid (what the ball alone would claim)
        cert_b, robust_b = sampled_certificate(allp, V, w_hat, W_p, est, sol, np.zeros_like(Q))
        bound_b, _ = margins(allp, V, w_hat, W_p, sol, robust_b, np.zeros_like(Q))
        rows.append((cert, bound, heur, 0.0, float(not est), cert_b - bound_b, float(np.any(Q))))
    out = np.array(rows)
    out[:, 3] = worst_hold(cases, rng)
    return out


def test_margin_bound_has_no_counterexample_and_the_heuristic_has_some():
    res = run_property(2000, seed=15)
    cert, bound, heur, worst, paper = res[:, 0], res[:, 1], res[:, 2], res[:, 3], res[:, 4] > 0
    tol = 1e-6 * np.maximum(1.0, np.abs(cert))
    # the claim: c(t) >= psi_0 + psi_1 V - Delta over the whole hold (so psi_0 + psi_1 V >= Delta => c >= 0)
    assert np.all(worst >= cert - bound - tol), np.flatnonzero(worst < cert - bound - tol)[:10]
    # the check can fail: without a margin the hold breaks the condition in many cases, and the old
    # heuristic margin is not a bound either (its counterexamples here are with the estimated model; with
    # the paper's scalar W the sqrt(N0 + Nj) robust term happened to cover it in this sample)
    assert np.sum(worst < cert - tol) > 100
    assert np.sum((worst < cert - heur - tol) & ~paper) > 0
    # and the ellipsoid matters: ignoring it (the ball alone) the claim fails in some ellipsoid cases
    blind, has_q = res[:, 5], res[:, 6] > 0
    assert has_q.sum() > 300 and np.sum((worst < blind - tol) & has_q) > 0
