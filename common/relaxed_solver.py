"""The solver of the relaxed distance QP (23) for M occluders at once (the reference of the CBF kernel).

A support/active-set method of our own around quadprog, chosen by measurement over quadprog and OSQP
(docs/benchmarks.md ``## cbf``): for fixed supports the KKT system is one 2x2 SPD system
(:mod:`common.support_kkt`, written once and shared with the compiled CBF kernel), whose weight formulas
also give the exact KKT check. Supports come from theta0 (warm, e.g. last frame: semismooth Newton steps on
theta, new supports = supports of the simplex projections of -Gamma^T theta / delta1 and Lambda^T theta /
delta2) or, cold, from one quadprog solve (dense Goldfarb-Idnani), then verified by the exact KKT test;
Newton with backtracking on the concave 2-D dual is the last resort. Iterative refinement (:func:`_refine`,
a residual correction on the same supports) gives a relative KKT residual ~1e-13 after two steps.
Coordinates [px]; the user-facing API with both gradients is :mod:`common.relaxed_distance`.
"""

from __future__ import annotations

import numpy as np

from common.errors import InvalidArgumentError
from common.support_kkt import support_system
from common.validation import as_array, positive

MAX_NEWTON = 30


def _support_solve(p0, p1, s, t, d1, d2):
    """:func:`common.support_kkt.support_system` for M problems: p0 (N0,2) target, p1 (M,Nj,2) occluders
    (centred), s (M,N0), t (M,Nj) 0/1 supports. Returns sol (M, 3+N0+Nj) = (theta, h_tilde, alpha, beta),
    theta always, the rest where ok (M,) bool: the supports pass the KKT check."""
    m = p1.shape[0]
    sol = np.zeros((m, 3 + p0.shape[0] + p1.shape[1]))
    ok = np.zeros(m, dtype=bool)
    for k in range(m):
        ok[k] = support_system(p0, p1[k], s[k], t[k], d1, d2, sol[k])
    return sol, ok


def _refine(p0, p1, s, t, alpha, beta, d1, d2):
    """One step of iterative refinement of the support-restricted KKT solution (same 2x2 reduction).

    Minimises 1/2 D^T H D + g^T D s.t. E D = 1 - E x over the supports (g = H x). The gradient g/2 is
    used minus its support mean (the simplex multiplier), computed from centred points, so the step
    does not reintroduce the rounding of the large multiplier it is meant to remove.
    """
    theta = alpha @ p0 - np.einsum("ml,mlk->mk", beta, p1)
    ns = s.sum(axis=1)
    nt = t.sum(axis=1)
    cs = (s @ p0) / ns[:, None]
    ct = np.einsum("ml,mlk->mk", t, p1) / nt[:, None]
    r0 = (p0[None, :, :] - cs[:, None, :]) * s[:, :, None]
    r1 = (p1 - ct[:, None, :]) * t[:, :, None]
    # g/2 - mean over the support:  alpha: eta.theta + d1 alpha ; beta: -eta.theta + d2 beta
    ra = s * (np.einsum("mik,mk->mi", r0, theta) + d1 * alpha)
    rb = t * (-np.einsum("mlk,mk->ml", r1, theta) + d2 * beta)
    ra -= s * (ra.sum(axis=1) / ns)[:, None]  # exact zero mean (rounding of the centroids)
    rb -= t * (rb.sum(axis=1) / nt)[:, None]
    ea = 1.0 - alpha.sum(axis=1)
    eb = 1.0 - beta.sum(axis=1)
    sxx = (
        1.0
        + np.einsum("mi,mi->m", r0[:, :, 0], r0[:, :, 0]) / d1
        + np.einsum("ml,ml->m", r1[:, :, 0], r1[:, :, 0]) / d2
    )
    syy = (
        1.0
        + np.einsum("mi,mi->m", r0[:, :, 1], r0[:, :, 1]) / d1
        + np.einsum("ml,ml->m", r1[:, :, 1], r1[:, :, 1]) / d2
    )
    sxy = (
        np.einsum("mi,mi->m", r0[:, :, 0], r0[:, :, 1]) / d1
        + np.einsum("ml,ml->m", r1[:, :, 0], r1[:, :, 1]) / d2
    )
    rhs = (
        cs * ea[:, None]
        - ct * eb[:, None]
        - np.einsum("mik,mi->mk", r0, ra) / d1
        + np.einsum("mlk,ml->mk", r1, rb) / d2
    )
    det = sxx * syy - sxy * sxy
    dth = np.empty_like(rhs)
    dth[:, 0] = (syy * rhs[:, 0] - sxy * rhs[:, 1]) / det
    dth[:, 1] = (sxx * rhs[:, 1] - sxy * rhs[:, 0]) / det
    da = s * ((ea / ns)[:, None] - (np.einsum("mik,mk->mi", r0, dth) + ra) / d1)
    db = t * ((eb / nt)[:, None] + (np.einsum("mlk,mk->ml", r1, dth) - rb) / d2)
    alpha = np.maximum(alpha + da, 0.0)
    beta = np.maximum(beta + db, 0.0)
    theta = alpha @ p0 - np.einsum("ml,mlk->mk", beta, p1)
    return alpha, beta, theta


def _simplex_project(y: np.ndarray) -> np.ndarray:
    """Euclidean projections (M,N) of the rows of y onto the unit simplex (sort-based, exact)."""
    u = -np.sort(-y, axis=1)
    css = np.cumsum(u, axis=1) - 1.0
    k = np.arange(1, y.shape[1] + 1)
    rho = np.count_nonzero(u - css / k > 0.0, axis=1)  # >= 1 always
    tau = css[np.arange(y.shape[0]), rho - 1] / rho
    return np.maximum(y - tau[:, None], 0.0)


def _dual(p0, p1, theta, d1, d2):
    """Dual function g(theta) of (23) (concave, C1; max g = h_tilde) and the inner minimisers.

    g = -|theta|^2 + min_alpha (2 theta.Gamma alpha + d1 |alpha|^2) + min_beta (-2 theta.Lambda beta + d2 |beta|^2),
    the inner minima being simplex projections; grad g = 2 (Gamma alpha - Lambda beta - theta).
    """
    alpha = _simplex_project(-(theta @ p0.T) / d1)
    beta = _simplex_project(np.einsum("mlk,mk->ml", p1, theta) / d2)
    gam = alpha @ p0 - np.einsum("ml,mlk->mk", beta, p1)
    g = (
        np.einsum("mk,mk->m", theta, 2.0 * gam - theta)
        + d1 * np.einsum("mi,mi->m", alpha, alpha)
        + d2 * np.einsum("ml,ml->m", beta, beta)
    )
    return g, alpha, beta, gam


def _quadprog_support(p0, p1, d1, d2):
    """Safeguard: solve one QP (23) with quadprog and return its supports (N0,), (Nj,)."""
    import quadprog

    n0, n1 = p0.shape[0], p1.shape[0]
    C = np.hstack((p0.T, -p1.T))  # theta = C x
    H = 2.0 * (C.T @ C + np.diag(np.r_[np.full(n0, d1), np.full(n1, d2)]))
    E = np.zeros((n0 + n1, 2))
    E[:n0, 0] = 1.0
    E[n0:, 1] = 1.0
    A = np.hstack((E, np.eye(n0 + n1)))
    bvec = np.r_[1.0, 1.0, np.zeros(n0 + n1)]
    x = quadprog.solve_qp(H, np.zeros(n0 + n1), A, bvec, meq=2)[0]
    return (x[:n0] > 1e-9).astype(float), (x[n0:] > 1e-9).astype(float)


def _store(out, k, s, t, sol) -> None:
    """Record supports s, t and their support solution sol (theta, h_tilde, alpha, beta) for problems k."""
    n0 = s.shape[-1]
    out["s"][k], out["t"][k], out["th"][k] = s, t, sol[..., :2]
    out["a"][k], out["b"][k] = sol[..., 3 : 3 + n0], sol[..., 3 + n0 :]


def _newton(p0, p1, theta, d1, d2, max_iter, out, todo):
    """Semismooth Newton on the concave dual g (backtracking ascent, so it cannot cycle) for the
    problems in ``todo`` (bool mask); writes converged supports/solutions into ``out``; returns done."""
    idx = np.flatnonzero(todo)
    q1 = p1[idx]
    theta = theta[idx].copy()
    m = idx.size
    g, al, be, gam = _dual(p0, q1, theta, d1, d2)
    done = np.zeros(m, dtype=bool)
    for _ in range(max_iter):
        s = (al > 0.0).astype(float)
        t = (be > 0.0).astype(float)
        sol, ok = _support_solve(p0, q1, s, t, d1, d2)
        new = ok & ~done
        if new.any():
            _store(out, idx[new], s[new], t[new], sol[new])
            out["ok"][idx[new]] = True
            done |= new
        if done.all():
            break
        d = sol[:, :2] - theta
        slope = 2.0 * np.einsum("mk,mk->m", gam - theta, d)
        tau = np.ones(m)
        pending = ~done
        for _ in range(40):  # backtracking (Armijo) on the concave dual
            cand = theta + tau[:, None] * d
            gc, alc, bec, gamc = _dual(p0, q1, cand, d1, d2)
            ok = pending & (gc >= g + 1e-4 * tau * slope)
            theta[ok], g[ok], al[ok], be[ok], gam[ok] = cand[ok], gc[ok], alc[ok], bec[ok], gamc[ok]
            pending &= ~ok
            if not pending.any():
                break
            tau = np.where(pending, 0.5 * tau, tau)
    result = np.zeros(todo.shape, dtype=bool)
    result[idx] = done
    return result


def _quadprog_route(p0, p1, d1, d2, out, todo):
    """Supports from quadprog, then the exact support solve; returns which passed the KKT check."""
    for k in np.flatnonzero(todo):
        s, t = _quadprog_support(p0, p1[k], d1, d2)
        sol, ok = _support_solve(p0, p1[k : k + 1], s[None], t[None], d1, d2)
        _store(out, k, s, t, sol[0])
        out["ok"][k] = ok[0]
    return todo & out["ok"]


def solve_relaxed_batch(
    target, occluders, delta1: float = 0.1, delta2: float = 0.1, theta0=None, refine: int = 2
):
    """Vectorised core of :func:`relaxed_distance` for M occluders with the same point count.

    Warm (theta0 (M,2) [px], e.g. the previous frame's theta): a few semismooth Newton steps on the 2-D
    dual, exact once the supports are right (usually the first step). Cold, or if that does not settle:
    supports from one quadprog solve, checked by the exact support KKT test, and Newton (up to
    MAX_NEWTON steps) from there if that check fails. refine: iterative-refinement steps (relative KKT
    residual ~1e-13 after 2). target (N0,2) [px]; occluders (M,Nj,2) [px].
    Returns (value (M,), alpha, beta, theta (M,2), s, t, cold (M,) bool: not solved from theta0).
    """
    target = as_array(target, "target", (None, 2))
    occluders = as_array(occluders, "occluders", (None, None, 2))
    if target.shape[0] == 0 or occluders.shape[1] == 0:
        raise InvalidArgumentError(
            "target" if target.shape[0] == 0 else "occluders", "needs at least one point"
        )
    delta1, delta2 = positive(delta1, "delta1"), positive(delta2, "delta2")
    centre = target.mean(axis=0)
    p0 = target - centre
    p1 = occluders - centre
    m, n0, n1 = p1.shape[0], p0.shape[0], p1.shape[1]
    out = {
        "s": np.zeros((m, n0)),
        "t": np.zeros((m, n1)),
        "th": np.zeros((m, 2)),
        "a": np.zeros((m, n0)),
        "b": np.zeros((m, n1)),
        "ok": np.zeros(m, dtype=bool),
    }
    every = np.ones(m, dtype=bool)
    done = np.zeros(m, dtype=bool)
    if theta0 is not None:
        done = _newton(p0, p1, np.array(theta0, dtype=float).reshape(m, 2), delta1, delta2, 3, out, every)
    cold = ~done
    if cold.any():
        done |= _quadprog_route(p0, p1, delta1, delta2, out, cold)
    if not done.all():
        _newton(p0, p1, out["th"], delta1, delta2, MAX_NEWTON, out, ~done)
    s_out, t_out, alpha, beta, theta = out["s"], out["t"], out["a"], out["b"], out["th"]
    for _ in range(refine):
        alpha, beta, theta = _refine(p0, p1, s_out, t_out, alpha, beta, delta1, delta2)
    value = (
        np.einsum("mk,mk->m", theta, theta)
        + delta1 * np.einsum("mi,mi->m", alpha, alpha)
        + delta2 * np.einsum("ml,ml->m", beta, beta)
    )
    return value, alpha, beta, theta, s_out, t_out, cold
