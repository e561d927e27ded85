"""Warm-started support checks of the relaxed distance (23) for the CBF filter, frame to frame.

The supports of alpha and beta from the last frame are checked exactly (the KKT formulas of
:mod:`common.relaxed_distance`), for all occluders in one vectorised pass (the numpy reference of the compiled kernel,
control_host/cbf/kernel.py); a pair that fails is re-solved by ``solve_relaxed_batch``.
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
