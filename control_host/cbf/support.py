"""Warm-started support checks of the relaxed distance (23) for the CBF filter, frame to frame.

The supports of alpha and beta from the last frame are checked exactly (the KKT formulas of
:mod:`common.relaxed_distance`), for all occluders in one vectorised pass (or pair by pair in plain
floats for 4 + 4 points); a pair that fails is re-solved by ``solve_relaxed_batch``.
"""

from __future__ import annotations

import numpy as np

from common.relaxed_distance import KKT_TOL, _simplex_project


def check_supports_stacked(points, mask, delta1: float, delta2: float):
    """Warm path of the relaxed QP for M pairs with N target and N occluder points, few numpy calls.

    points (M,2,N,2): [:,0] the target points, [:,1] the occluder points [px]; mask (M,2,N) 0/1 supports
    (e.g. last frame's). Solves the support system of every pair and checks its KKT conditions.
    Returns (theta (M,2) [px], weights (M,2,N) = (alpha, beta), value (M,) [px^2], ok (M,) bool); rows
    with ok False must be re-solved (:func:`solve_relaxed_batch`). Unchecked hot-path kernel (the
    caller validates: CbfFilter.filter), no refinement
    (relative KKT residual ~1e-10, ample for the CBF). The value uses the dual identity
    h_tilde = (c_S - c_T).theta + delta1/|S| + delta2/|T|, exact at the support solution.
    """
    m = points.shape[0]
    q = points * _SIGN  # signed points: alpha-part negated so both parts share one formula
    dinv = _dinv(delta1, delta2)
    n = mask.sum(axis=2)[..., None]  # (M,2,1)
    c = (mask[:, :, None, :] @ q)[:, :, 0, :] / n  # (M,2,2) support centroids (signed)
    r = q - c[:, :, None, :]
    rf = r.reshape(m, -1, 2)
    A = (rf * (mask * dinv).reshape(m, -1, 1)).transpose(0, 2, 1) @ rf + _EYE2  # I + S_S/d1 + S_T/d2
    rhs = -c.sum(axis=1)  # c_S - c_T in unsigned coordinates
    a, b, d = A[:, 0, 0], A[:, 0, 1], A[:, 1, 1]
    adj = np.empty((m, 2, 2))  # adjugate of the 2x2 SPD matrix (np.stack is slow for tiny arrays)
    adj[:, 0, 0] = d
    adj[:, 1, 1] = a
    adj[:, 0, 1] = adj[:, 1, 0] = -b
    theta = (adj @ rhs[:, :, None])[:, :, 0] / (a * d - b * b)[:, None]
    f = (r @ theta[:, None, :, None])[..., 0] * dinv + 1.0 / n  # support formulas (M,2,N)
    ok = (f * (1.0 - 2.0 * mask)).reshape(m, -1).max(axis=1) <= KKT_TOL
    value = (rhs * theta).sum(axis=1) + ((1.0 / dinv) / n).reshape(m, 2).sum(axis=1)
    return theta, np.maximum(f, 0.0) * mask, value, ok


_EYE2 = np.eye(2)[None]
_DINV: dict[tuple[float, float], np.ndarray] = {}


def _dinv(delta1: float, delta2: float) -> np.ndarray:
    key = (delta1, delta2)
    if key not in _DINV:
        _DINV[key] = np.array([1.0 / delta1, 1.0 / delta2])[None, :, None]
    return _DINV[key]


def projected_supports_stacked(points, theta, delta1: float, delta2: float) -> np.ndarray:
    """Supports (M,2,N) of the simplex projections at theta (M,2): one semismooth Newton step's guess."""
    m, n = points.shape[0], points.shape[2]
    q = points * _SIGN
    y = (q @ theta[:, None, :, None])[..., 0] * np.array([1.0 / delta1, 1.0 / delta2])[None, :, None]
    return (_simplex_project(y.reshape(2 * m, n)) > 0.0).astype(float).reshape(m, 2, n)


_SIGN = np.array([-1.0, 1.0])[None, :, None, None]


def check_support_pair(target, occluder, s_alpha, s_beta, delta1: float, delta2: float):
    """:func:`check_supports_stacked` for one pair in plain Python floats (faster for 4 + 4 points).

    target, occluder: sequences of (x, y) [px]; s_alpha, s_beta: 0/1 supports. Same support system:
    centroids c_S, c_T, A = I + Sigma_S / d1 + Sigma_T / d2, theta = A^-1 (c_S - c_T), weight formulas
    alpha_i = 1/|S| - (eta_0^i - c_S).theta / d1, beta_l = 1/|T| + (eta_j^l - c_T).theta / d2.
    Returns (theta (x, y) [px], alpha list, beta list, value [px^2], ok); unchecked hot-path kernel.
    """
    i1, i2 = 1.0 / delta1, 1.0 / delta2
    on_s = [q for q, s in zip(target, s_alpha, strict=False) if s]
    on_t = [q for q, s in zip(occluder, s_beta, strict=False) if s]
    if not on_s or not on_t:  # no support: nothing to check, the caller solves it cold
        return (0.0, 0.0), [0.0] * len(target), [0.0] * len(occluder), 0.0, False
    ns, nt = float(len(on_s)), float(len(on_t))
    sx = sum([q[0] for q in on_s]) / ns
    sy = sum([q[1] for q in on_s]) / ns
    tx = sum([q[0] for q in on_t]) / nt
    ty = sum([q[1] for q in on_t]) / nt
    axx = ayy = 1.0
    axy = 0.0
    for x, y in on_s:
        rx, ry = x - sx, y - sy
        axx += rx * rx * i1
        axy += rx * ry * i1
        ayy += ry * ry * i1
    for x, y in on_t:
        rx, ry = x - tx, y - ty
        axx += rx * rx * i2
        axy += rx * ry * i2
        ayy += ry * ry * i2
    bx, by = sx - tx, sy - ty
    det = axx * ayy - axy * axy
    thx = (ayy * bx - axy * by) / det
    thy = (axx * by - axy * bx) / det
    ok = True
    a0, b0 = 1.0 / ns, 1.0 / nt
    alpha = []
    for (x, y), s in zip(target, s_alpha, strict=False):
        f = a0 - ((x - sx) * thx + (y - sy) * thy) * i1
        if s:
            ok = ok and f >= -KKT_TOL
            alpha.append(f if f > 0.0 else 0.0)
        else:
            ok = ok and f <= KKT_TOL
            alpha.append(0.0)
    beta = []
    for (x, y), s in zip(occluder, s_beta, strict=False):
        f = b0 + ((x - tx) * thx + (y - ty) * thy) * i2
        if s:
            ok = ok and f >= -KKT_TOL
            beta.append(f if f > 0.0 else 0.0)
        else:
            ok = ok and f <= KKT_TOL
            beta.append(0.0)
    value = bx * thx + by * thy + delta1 / ns + delta2 / nt
    return (thx, thy), alpha, beta, value, ok
