"""The relaxed distance (23) between the convex hulls of image point sets, and its gradient (24)-(30).

All coordinates are image pixels [px]; a point set is an (N, 2) array whose convex hull over-approximates
an object's image (eq. 6). Repeated and collinear points are allowed everywhere.

Relaxed distance (23), with alpha and beta on the unit simplices and theta = Gamma alpha - Lambda beta:

    h_tilde = min ||theta||^2 + delta1 ||alpha||^2 + delta2 ||beta||^2          # [px^2]

Solved exactly by common/relaxed_solver.py (supports from Newton or quadprog, checked by the support KKT
system of common/support_kkt.py, then refined: relative KKT residual ~1e-13, :func:`kkt_residual`).

Gradient (Danskin): the feasible set does not depend on eta and the minimiser is unique, so h_tilde is
continuously differentiable with d h/d eta_0^i = 2 alpha_i theta and d h/d eta_j^l = -2 beta_l theta, even
where strict complementarity fails (there every encapsulating active set of eq. 31 gives this same
gradient; tests/common/test_geometry.py checks it). :func:`relaxed_distance_kkt` computes the same gradient
literally by the paper's sensitivity system (26)-(30).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.errors import InvalidArgumentError
from common.relaxed_solver import solve_relaxed_batch
from common.validation import as_array, positive


@dataclass(frozen=True)
class RelaxedDistance:
    """Solution of the relaxed distance QP (23) between a target and one occluder."""

    value: float  # h_tilde [px^2]
    alpha: np.ndarray  # (N0,) convex weights of the target points
    beta: np.ndarray  # (Nj,) convex weights of the occluder points
    theta: np.ndarray  # (2,) Gamma alpha - Lambda beta [px]
    grad_target: np.ndarray  # (N0, 2) d h_tilde / d eta_0^i [px]
    grad_occluder: np.ndarray  # (Nj, 2) d h_tilde / d eta_j^l [px]
    active_alpha: tuple[int, ...]  # I_alpha: indices with alpha_i = 0 (active constraint alpha_i >= 0)
    active_beta: tuple[int, ...]  # I_beta: indices with beta_l = 0
    kkt_residual: float = 0.0  # max KKT violation, relative (see kkt_residual())


def _check_relaxed_args(target, occluder, delta1, delta2):
    p0 = as_array(target, "target", (None, 2))
    p1 = as_array(occluder, "occluder", (None, 2))
    if p0.shape[0] == 0:
        raise InvalidArgumentError("target", "needs at least one point")
    if p1.shape[0] == 0:
        raise InvalidArgumentError("occluder", "needs at least one point")
    return p0, p1, positive(delta1, "delta1"), positive(delta2, "delta2")


def kkt_residual(target, occluder, alpha, beta, delta1: float, delta2: float) -> float:
    """Max violation of the KKT conditions of (23) at (alpha, beta), relative to the objective-gradient scale.

    Stationarity terms 2 (eta_i . theta + delta alpha_i) are computed in centred coordinates and divided by
    max(1, max_i |2 eta_i . theta|): floating point cannot do better than ~1e-16 of that scale.
    """
    centre = target.mean(axis=0)
    p0, p1 = target - centre, occluder - centre
    theta = p0.T @ alpha - p1.T @ beta
    ga = 2.0 * (p0 @ theta + delta1 * alpha)  # gradient of the objective in alpha
    gb = 2.0 * (-p1 @ theta + delta2 * beta)
    scale = max(1.0, float(np.max(np.abs(ga))), float(np.max(np.abs(gb))))
    res = [abs(alpha.sum() - 1.0), abs(beta.sum() - 1.0), max(0.0, -alpha.min()), max(0.0, -beta.min())]
    for g, x in ((ga, alpha), (gb, beta)):
        on = x > 0
        nu = g[on].mean()  # multiplier of the simplex equality
        res.append(float(np.max(np.abs(g[on] - nu))) / scale)
        if (~on).any():
            res.append(max(0.0, float(nu - g[~on].min())) / scale)  # multipliers of alpha_k >= 0 must be >= 0
    return float(max(res))


def relaxed_distance(target, occluder, delta1: float = 0.1, delta2: float = 0.1) -> RelaxedDistance:
    """h_tilde of eq. (23) with the closed-form (Danskin) gradient. target (N0,2), occluder (Nj,2) [px]."""
    p0, p1, d1, d2 = _check_relaxed_args(target, occluder, delta1, delta2)
    value, alpha, beta, theta, s, t, _ = solve_relaxed_batch(p0, p1[None], d1, d2)
    alpha, beta, theta = alpha[0], beta[0], theta[0]
    return RelaxedDistance(
        value=float(value[0]),
        alpha=alpha,
        beta=beta,
        theta=theta,
        grad_target=2.0 * alpha[:, None] * theta[None, :],
        grad_occluder=-2.0 * beta[:, None] * theta[None, :],
        active_alpha=tuple(int(i) for i in np.flatnonzero(s[0] == 0)),
        active_beta=tuple(int(i) for i in np.flatnonzero(t[0] == 0)),
        kkt_residual=kkt_residual(p0, p1, alpha, beta, d1, d2),
    )


def kkt_gradient(target, occluder, active_alpha, active_beta, delta1: float, delta2: float):
    """Gradient of F(eta; I_alpha, I_beta) (24) by the paper's KKT sensitivity system (26)-(30).

    z = (theta, alpha, beta); Q = blkdiag(2 I2, 2 delta1 I, 2 delta2 I); equalities A z = b with
    A = [[-I2, Gamma, -Lambda], [0, 1^T, 0], [0, 0, 1^T]], b = (0, 0, 1, 1); active bounds G z = 0.
    Returns (value, z, grad (N0+Nj, 2)). Coordinates are used as given (the caller may centre them).
    """
    n0, n1 = target.shape[0], occluder.shape[0]
    n = 2 + n0 + n1
    Q = np.diag(np.r_[2.0, 2.0, np.full(n0, 2.0 * delta1), np.full(n1, 2.0 * delta2)])
    A = np.zeros((4, n))
    A[:2, :2] = -np.eye(2)
    A[:2, 2 : 2 + n0] = target.T
    A[:2, 2 + n0 :] = -occluder.T
    A[2, 2 : 2 + n0] = 1.0
    A[3, 2 + n0 :] = 1.0
    rows = [2 + i for i in active_alpha] + [2 + n0 + l for l in active_beta]
    G = np.zeros((len(rows), n))
    G[np.arange(len(rows)), rows] = -1.0
    na, ng = 4, len(rows)
    K = np.zeros((n + na + ng, n + na + ng))  # (28), ordered (z, lambda_A, lambda_G); rows (Q; A; G)
    K[:n, :n] = Q
    K[:n, n : n + na] = A.T
    K[:n, n + na :] = G.T
    K[n : n + na, :n] = A
    K[n + na :, :n] = G
    rhs0 = np.zeros(n + na + ng)
    rhs0[n + 2 : n + 4] = 1.0
    x = np.linalg.solve(K, rhs0)  # (26) with the active set fixed: z* and the multipliers
    z, lam_a = x[:n], x[n : n + na]
    # (29): d/d eta of (26). Parameter k = 2*point + coord; dA has a single +-1 in row coord.
    npar = 2 * (n0 + n1)
    R = np.zeros((n + na + ng, npar))
    for pt in range(n0 + n1):
        col = 2 + pt
        sign = 1.0 if pt < n0 else -1.0
        for c in range(2):
            k = 2 * pt + c
            R[col, k] = -sign * lam_a[c]  # -(dA^T lambda_A)
            R[n + c, k] = -sign * z[col]  # -(dA z)
    dz = np.linalg.solve(K, R)[:n]
    grad = (z @ Q @ dz).reshape(n0 + n1, 2)  # (30)
    return float(0.5 * z @ Q @ z), z, grad


def relaxed_distance_kkt(target, occluder, delta1: float = 0.1, delta2: float = 0.1) -> RelaxedDistance:
    """Like :func:`relaxed_distance`, but the gradient comes from the KKT linear system (29)-(30)."""
    p0, p1, d1, d2 = _check_relaxed_args(target, occluder, delta1, delta2)
    sol = relaxed_distance(p0, p1, d1, d2)
    centre = p0.mean(axis=0)
    value, z, grad = kkt_gradient(p0 - centre, p1 - centre, sol.active_alpha, sol.active_beta, d1, d2)
    n0 = p0.shape[0]
    return RelaxedDistance(
        value=value,
        alpha=z[2 : 2 + n0],
        beta=z[2 + n0 :],
        theta=z[:2],
        grad_target=grad[:n0],
        grad_occluder=grad[n0:],
        active_alpha=sol.active_alpha,
        active_beta=sol.active_beta,
        kkt_residual=kkt_residual(p0, p1, np.maximum(z[2 : 2 + n0], 0), np.maximum(z[2 + n0 :], 0), d1, d2),
    )
