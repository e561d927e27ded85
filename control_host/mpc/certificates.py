"""Exact optimal certificates of the dual distance problem (18) for (occluder, stage) pairs.

For two convex point sets the best dual direction nu of (18) is a vertex-vertex direction or an edge
normal, so the maximum of -xi-zeta over those candidates is the exact distance (strong duality), and
xi = -min Gamma^T nu, zeta = max Lambda^T nu, delta = clip(d_min + xi + zeta, 0, d_min) satisfy
(19e)-(19g) and (20) exactly. Units: points and distances [px], nu unit-free (||nu|| = 1, or 0 when
the sets overlap).
"""

from __future__ import annotations

import numpy as np

_PAIRS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    if n not in _PAIRS:
        _PAIRS[n] = np.triu_indices(n, 1)
    return _PAIRS[n]


def exact_certificates(gam: np.ndarray, lam: np.ndarray, d_min: float):
    """Optimal certificates of (18) for S (occluder, stage) pairs. gam (S,N0,2), lam (S,Nj,2) [px].
    Returns nu (S,2), xi (S,), zeta (S,), delta (S,) with -xi-zeta = exact distance (0 if overlapping).

    Candidate directions: every vertex-vertex difference and both normals of every pair within each
    set (this contains every edge normal of both hulls); the optimum of (18) is one of them."""
    S = gam.shape[0]
    diff = (gam[:, :, None, :] - lam[:, None, :, :]).reshape(S, -1, 2)
    ig, jg = _pairs(gam.shape[1])
    il, jl = _pairs(lam.shape[1])
    e = np.concatenate((gam[:, jg] - gam[:, ig], lam[:, jl] - lam[:, il]), axis=1)
    normal = np.stack((-e[..., 1], e[..., 0]), axis=-1)
    c = np.concatenate((diff, normal, -normal), axis=1)
    c /= np.maximum(np.sqrt(c[..., 0] ** 2 + c[..., 1] ** 2), 1e-12)[..., None]
    lo = np.min(gam @ c.transpose(0, 2, 1), axis=1)  # (S, C): min_i gamma_i . nu
    hi = np.max(lam @ c.transpose(0, 2, 1), axis=1)  # max_l lambda_l . nu
    val = lo - hi
    best = np.argmax(val, axis=1)
    rows = np.arange(S)
    bound = val[rows, best]
    sep = bound > 0.0
    nu = c[rows, best] * sep[:, None]  # overlapping: the trivial certificate nu = 0 (bound 0)
    xi = np.where(sep, -lo[rows, best], 0.0)
    zeta = np.where(sep, hi[rows, best], 0.0)
    delta = np.clip(d_min + xi + zeta, 0.0, d_min)
    return nu, xi, zeta, delta
